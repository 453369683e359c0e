"""Validation touches: which ones judge the pose, and the verdict they add up to."""

import numpy as np

from selfcal_core.validate import Check, Validation

R = np.zeros(3)


def test_a_touch_aborted_without_contact_is_inconclusive_and_a_miss_fails():
    good = Check(1, R, "touched", 0.001, 5)
    limit = Check(2, R, "aborted: joint 5 at its limit (-2.877 rad)", None, 0)
    refused = Check(3, R, "refused: contact pose unreachable along the approach", None, 0)
    miss = Check(4, R, "missed", None, 0)
    hit_early = Check(5, R, "aborted: force limit (31.0 N > 30 N)", 0.012, 1)  # a contact: it counts
    assert [c.conclusive for c in (good, limit, refused, miss, hit_early)] == [True, False, False, True, True]
    v = Validation([good, limit, refused], 0.004, 3)
    assert v.passed and v.failed() == [] and v.conclusive == 1
    assert v.to_json()["conclusive"] == 1 and v.to_json()["checks"][1]["conclusive"] is False
    assert not Validation([good, miss], 0.004, 2).passed  # nothing where the pose puts a surface
    assert Validation([good, hit_early], 0.004, 2).failed() == [hit_early]
    assert not Validation([limit, refused], 0.004, 2).passed  # nothing judged the pose
