"""The skill's motion profiles, pure: a move from rest to rest bounded by its speed; a slide
whose last stretch goes slowly."""

import numpy as np
import pytest

from selfcal_core.actions import RAMP_TIME
from selfcal_core.drivers.skill import rest_to_rest, slide_schedule


@pytest.mark.parametrize("length, speed", [(0.3, 0.25), (2.0, 0.03), (0.075, 0.25), (0.01, 0.25), (1e-4, 0.03)])
def test_a_move_from_rest_to_rest_never_exceeds_its_speed_and_ends_where_it_should(length, speed):
    dt = 0.001
    u = rest_to_rest(length, speed, dt)
    v = np.diff(np.concatenate([[0.0], u, [u[-1]]])) / dt  # from rest, to rest
    assert u[-1] == pytest.approx(length, abs=1e-12)
    assert np.all(v >= -1e-12) and v.max() <= speed * (1 + 1e-9)
    # at most the ramp's acceleration (a short way ramps in less time, not harder)
    assert np.abs(np.diff(v)).max() / dt <= np.pi * speed / (2 * RAMP_TIME) * 1.01
    # and no slower than it must be: the cruise at speed, a ramp's time more
    assert len(u) * dt <= length / speed + RAMP_TIME + dt
    if length >= speed * RAMP_TIME:
        assert v.max() == pytest.approx(speed, rel=1e-3)


def test_a_way_of_no_length_holds_still():
    assert np.all(rest_to_rest(0.0, 0.1, 0.001) == 0.0)


@pytest.mark.parametrize("length, slow", [(0.08, 0.0), (0.08, 0.03), (0.08, 0.08), (0.013, 0.004)])
def test_a_slide_goes_at_its_speed_then_its_slow_stretch_at_the_slow_speed(length, slow):
    dt, speed, slow_speed = 0.001, 0.02, 0.01
    s = slide_schedule(length, slow, speed, slow_speed, dt)
    v = np.diff(np.concatenate([[0.0], s])) / dt
    assert s[-1] == pytest.approx(length, abs=1e-12) and np.all(v > 0)
    fast = s <= length - slow + 1e-12
    assert np.all(v[fast] <= speed * (1 + 1e-9)) and np.all(v[~fast] <= slow_speed * (1 + 1e-9))
    assert fast.sum() * dt == pytest.approx((length - slow) / speed, abs=dt)
    # no slower than it must be
    assert len(s) * dt <= (length - slow) / speed + slow / slow_speed + 2 * dt
