import dataclasses

import numpy as np
import pytest

from selfcal_core.types import COMMAND_LIMITS, Outcome, OutcomeKind, SlideCommand

GOOD = SlideCommand(1, np.array([0.5, 0.1, 0.2]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
                    np.array([0.0, 0.0, 0.0, 1.0]), 0.12, 0.2, 0.08, 0.01, q_start=np.zeros(7),
                    via_base=np.array([[0.4, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0]]), lead_ee=np.array([0.0, 0.0, 0.1]))


@pytest.mark.parametrize("kind", list(OutcomeKind))
@pytest.mark.parametrize("reason", ["", "force limit (31.2 N > 30 N): on the way"])
def test_outcomes_read_back_from_their_text(kind, reason):
    o = Outcome(kind, reason)
    assert Outcome.parse(str(o)) == o
    assert o.failed == (kind in (OutcomeKind.ABORTED, OutcomeKind.REFUSED))


def test_an_unknown_outcome_is_refused_by_its_text():
    with pytest.raises(ValueError, match="'exploded: boom'"):
        Outcome.parse("exploded: boom")


def test_a_planned_command_passes_its_check():
    GOOD.check(nq=7)


@pytest.mark.parametrize("change, field", [
    (dict(slide_base=np.array([np.nan, 0.0, 0.0])), "slide_base"),
    (dict(r_base=np.array([np.inf, 0.0, 0.0])), "r_base"),
    (dict(r_base=np.array([5.0, 0.0, 0.0])), "r_base"),
    (dict(n_base=np.array([0.0, 0.0, 2.0])), "n_base"),
    (dict(quat_base_ee=np.zeros(4)), "quat_base_ee"),
    (dict(quat_base_ee=np.array([0.0, 0.0, 0.0])), "quat_base_ee"),
    (dict(slide_base=np.array([0.0, 0.0, 1.0])), "perpendicular"),
    (dict(via_base=np.full((1, 7), np.nan)), "via_base"),
    (dict(via_base=np.array([[0.4, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0]])), "via_base"),
    (dict(lead_ee=np.array([np.nan, 0.0, 0.0])), "lead_ee"),
    (dict(lead_ee=np.array([1.0, 0.0, 0.0])), "lead_ee"),
    (dict(q_start=np.zeros(6)), "q_start"),
    (dict(event_spacing=1e-300), "event_spacing"),
    (dict(max_slide=5.0), "max_slide"),
    (dict(standoff=float("nan")), "standoff"),
    (dict(overshoot=-0.1), "overshoot"),
    (dict(slow_distance=100.0), "slow_distance"),
    (dict(slow_slide=-0.01), "slow_slide"),
    (dict(slow_slide=GOOD.max_slide + 0.01), "slow_slide"),
    (dict(action=0), "action"),
    (dict(hop_from=1), "hop_from"),  # GOOD is action 1: a hop from itself
    (dict(action=3, hop_from=2), "hop_via_base"),
    (dict(action=3, hop_from=2, hop_via_base=np.full((2, 7), np.nan)), "hop_via_base"),
    (dict(action=3, hop_from=2, hop_via_base=np.array([[0.4, 0.0, 0.5, 0, 0, 0, 1.0]]), hop_slow_distance=9.0),
     "hop_slow_distance"),
])
def test_a_command_no_arm_should_execute_is_refused_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(GOOD, **change).check(nq=7)


def test_the_limits_hold_every_default_plan():
    from selfcal_core.config import ActionConfig

    a = ActionConfig()
    for name, value in (("standoff", a.standoff), ("overshoot", a.overshoot), ("max_slide", a.max_slide),
                        ("event_spacing", a.event_spacing)):
        lo, hi = COMMAND_LIMITS[name]
        assert lo <= value <= hi and lo <= 0.5 * value, name  # (a start at half the standoff too)
