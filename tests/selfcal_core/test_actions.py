import dataclasses

import numpy as np
import pytest

from selfcal_core import se3
from selfcal_core.actions import (CHECK_MARGINS, CHECK_PLACES, HAND_TILT, MIN_STANDOFF, TRANSIT_SETTLE, ActionSelector,
                                  Candidates, check_places, hand_quat, interior_candidates, least_clearance, plan_slide,
                                  spread_poses)
from selfcal_core.config import ActionConfig
from selfcal_core.types import TRANSIT_BACKOFF, Outcome


def box_candidates():
    # two segments: a top (normal +z) with many candidates, a side (normals +x and -y)
    r = np.array([[0, 0, 1.0]] * 5 + [[1.0, 0, 0.5], [0.5, -1.0, 0.5]])
    n = np.array([[0, 0, 1.0]] * 5 + [[1.0, 0, 0], [0, -1.0, 0]])
    seg = np.array([0] * 5 + [1, 1])
    return Candidates(r, n, seg, np.array([[0, 0, 1.0], [0.75, -0.5, 0.5]]))


def test_sparsity_prefers_normals_unlike_previous_actions():
    sel = ActionSelector(box_candidates(), ActionConfig(switch_prob=0.0), np.random.default_rng(0))
    sel.previous_normals = [np.array([0, 0, 1.0]), np.array([1.0, 0, 0])]
    rho = sel.sparsity(np.arange(7))
    np.testing.assert_allclose(rho[:5], 0.0, atol=1e-7)
    np.testing.assert_allclose(rho[5:], [0.0, np.pi / 2], atol=1e-7)
    # in the side segment the -y candidate (90 deg from both) wins
    i, plan = sel.select(lambda i, d: "plan", allowed=np.array([False] * 5 + [True, True]))
    assert i == 6 and plan == "plan"
    np.testing.assert_allclose(sel.previous_normals[-1], [0, -1, 0])


def test_infeasible_candidates_are_skipped_in_order_of_sparsity():
    sel = ActionSelector(box_candidates(), ActionConfig(switch_prob=0.0), np.random.default_rng(1))
    sel.previous_normals = [np.array([0, -1.0, 0])]
    tried = []

    def feasible(i, d):
        tried.append(i)
        return None if i == 5 else "ok"  # the +x candidate (most sparse) cannot be reached

    i, _ = sel.select(feasible, allowed=np.array([False] * 5 + [True, True]))
    assert tried == [5, 6] and i == 6


def test_select_raises_when_nothing_is_feasible():
    sel = ActionSelector(box_candidates(), ActionConfig(), np.random.default_rng(2))
    try:
        sel.select(lambda i, d: None)
    except RuntimeError as exc:
        assert "no feasible" in str(exc)
    else:
        raise AssertionError("expected RuntimeError")


def test_slide_direction_is_tangent_and_points_into_the_segment():
    sel = ActionSelector(box_candidates(), ActionConfig(), np.random.default_rng(3))
    d = sel.slide_direction(5)  # +x face, segment centre at y = -0.5
    assert abs(d @ np.array([1.0, 0, 0])) < 1e-9 and np.isclose(np.linalg.norm(d), 1.0)
    assert d[1] < 0


def test_hand_quat_points_the_fingers_into_the_surface():
    n, d = np.array([0.0, 0.6, 0.8]), np.array([1.0, 0, 0])
    q = hand_quat(np.array([0, 0, 1.0]), n, d, 0.0)
    np.testing.assert_allclose(se3.quat_rotate(q, [0, 0, 1.0]), -n, atol=1e-9)
    np.testing.assert_allclose(se3.quat_rotate(q, [1.0, 0, 0]), d, atol=1e-9)


def test_variance_reduction_is_the_kalman_update_of_the_slides_events():
    """Against the information form (Sigma^-1 + J^T J / sigma^2)^-1, events built one by one."""
    c = box_candidates()
    cfg = ActionConfig(strategy="uncertainty", max_slide=0.05, event_spacing=0.01)
    sel = ActionSelector(c, cfg, np.random.default_rng(4))
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6)) * np.array([0.01] * 3 + [0.03] * 3)
    cov = A @ A.T + 1e-8 * np.eye(6)
    T = se3.pose_from_xyz_rpy([0.1, -0.2, 0.05, 0.1, -0.05, 0.3])
    scale = np.array([0.005] * 3 + [0.01] * 3)
    got = sel.variance_reduction(T, cov, 0.004, scale)
    T_base_world = se3.inverse(T)
    for i in range(len(c.r)):
        n = se3.quat_rotate(T_base_world[3:], c.n[i])
        v = se3.quat_rotate(T_base_world[3:], sel.slide_direction(i))
        rows = [np.concatenate([n, np.cross(se3.transform_points(T_base_world, c.r[i]) + s * v, n)])
                for s in np.arange(6) * 0.01]
        J = np.stack(rows)
        post = np.linalg.inv(np.linalg.inv(cov) + J.T @ J / 0.004**2)
        np.testing.assert_allclose(got[i], ((np.diag(cov) - np.diag(post)) / scale**2).sum(), rtol=1e-6)


def test_uncertainty_strategy_goes_where_the_estimate_is_weakest():
    c = box_candidates()
    sel = ActionSelector(c, ActionConfig(strategy="uncertainty"), np.random.default_rng(4))
    scale = np.array([0.005] * 3 + [0.01] * 3)
    cov = np.diag([1e-6, 1e-4, 1e-6, 1e-8, 1e-8, 1e-8])  # y is the uncertain axis (1 cm std)
    score = sel.variance_reduction(se3.IDENTITY, cov, 0.005, scale)
    i, _ = sel.select(lambda i, d: "ok", score=score)
    assert i == 6  # the -y face
    # a single event on it (no slide) sees the whole y variance: v^2 / (v + sigma^2)
    one = ActionSelector(c, ActionConfig(strategy="uncertainty", max_slide=0.005, event_spacing=0.01),
                         np.random.default_rng(4))
    score = one.variance_reduction(se3.IDENTITY, cov, 0.005, scale)
    np.testing.assert_allclose(score[6], (1e-4**2 / (1e-4 + 0.005**2) + 1e-12) / 0.005**2, rtol=1e-3)
    # a yaw uncertainty: only side faces see it, through their lever arm (the +x face's contact
    # at y = 0 has none at its start, and its slide towards y = -0.5 sweeps one)
    cov = np.diag([0, 0, 0, 0, 0, 1e-4])
    score = sel.variance_reduction(se3.IDENTITY, cov, 0.005, scale)
    np.testing.assert_allclose(score[:5], 0.0, atol=1e-9)
    assert score[6] > score[5] > 0.0


def test_a_candidate_whose_action_aborted_is_not_chosen_again():
    sel = ActionSelector(box_candidates(), ActionConfig(strategy="uncertainty"), np.random.default_rng(5))
    score = np.array([0.001] * 5 + [0.01, 0.002])
    i, _ = sel.select(lambda i, d: "ok", score=score, allowed=np.array([False] * 5 + [True, True]))
    assert i == 5
    sel.report(i, Outcome.aborted("contact on the way to the start"))
    j, _ = sel.select(lambda i, d: "ok", score=score, allowed=np.array([False] * 5 + [True, True]))
    assert j == 6


def test_rate_among_takes_the_most_score_per_second_of_the_first_feasible_candidates():
    # scores apart by more than the random near-tie factor (0.8-1), so the order is 5, 6, 4, 3, ...
    score = np.array([0.0001, 0.0002, 0.0005, 0.001, 0.004, 0.02, 0.01])
    seconds = {0: 1.0, 1: 1.0, 2: 1.0, 3: 10.0, 4: 10.0, 5: 60.0, 6: 20.0}  # by candidate

    def pick(among, feasible=lambda i, d: i):
        sel = ActionSelector(box_candidates(), ActionConfig(strategy="uncertainty", rate_among=among),
                             np.random.default_rng(7))
        tried = []
        i, plan = sel.select(lambda i, d: tried.append(i) or feasible(i, d), score=score,
                             duration=lambda plan: seconds[plan])
        assert plan == i and np.array_equal(sel.previous_normals[-1], box_candidates().n[i])
        return i, tried

    assert pick(1) == (5, [5])  # the best score, whatever it costs
    # of the first two feasible (5: 0.02 in 60 s, 6: 0.01 in 20 s), the one of more score per second
    assert pick(2) == (6, [5, 6])
    # three: candidate 4 (0.004 in 10 s) beats 5 and 3; an infeasible one is not counted
    assert pick(3, lambda i, d: None if i == 6 else i) == (4, [5, 6, 4, 3])
    # fewer feasible than asked for: the best rate among those found
    assert pick(4, lambda i, d: i if i in (5, 6) else None)[0] == 6

def test_a_candidate_infeasible_under_one_estimate_is_tried_first_again_under_the_next():
    """Planning infeasibility holds for the estimate it was found under: the most informative
    candidate, unreachable twice, is still the first one checked at the next selection."""
    sel = ActionSelector(box_candidates(), ActionConfig(strategy="uncertainty"), np.random.default_rng(6))
    score = np.array([0.001] * 5 + [0.01, 0.002])
    allowed = np.array([False] * 5 + [True, True])
    for _ in range(3):
        tried = []
        i, _ = sel.select(lambda i, d: tried.append(i) or (None if i == 5 else "ok"), score=score, allowed=allowed)
        assert i == 6 and tried == [5, 6]
    i, _ = sel.select(lambda i, d: "ok", score=score, allowed=allowed)  # reachable under this estimate
    assert i == 5


def test_interpolate_poses_spacing_and_ends():
    from selfcal_core.actions import interpolate_poses

    a = se3.pose_from_xyz_rpy([0, 0, 0, 0, 0, 0])
    b = se3.pose_from_xyz_rpy([0.3, 0, 0, 0, 0, 2.0])
    b_flipped = np.concatenate([b[:3], -b[3:]])  # the same pose
    for target in (b, b_flipped):
        path = interpolate_poses(a, target, 0.01, 0.2)
        np.testing.assert_allclose(path[0], a)
        assert np.allclose(path[-1][:3], b[:3]) and se3.geodesic_angle(path[-1][3:], b[3:]) < 1e-9
        pts = se3.transform_points(path[:, None, :], np.array([[0.2, 0, 0], [0, 0.2, 0]]))
        assert np.linalg.norm(np.diff(pts, axis=0), axis=-1).max() <= 0.01 + 1e-9
    assert len(interpolate_poses(b, b_flipped, 0.01, 0.2)) == 2


def test_plan_slide_enters_a_compartment_from_the_front_and_slows_near_the_object():
    """Two boards of a shelf (base frame = world): a contact on the lower board under the upper
    one. From home above the shelf's front the straight way to the point behind the start runs
    through the upper board; the planned route goes to a point in front of it first, and the
    transit slows down where it passes within slow_clearance of the boards."""
    boards = [(np.array([0.3, -0.4, 0.42]), np.array([0.8, 0.4, 0.44])),
              (np.array([0.3, -0.4, 0.78]), np.array([0.8, 0.4, 0.80]))]

    def clearance_of(T):  # the hand as its frame origin: distance to the nearest board
        p = np.atleast_2d(T)[:, :3]
        return np.min([np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1) for lo, hi in boards],
                      axis=0)

    home = np.array([0.2, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    args = (np.array([0.55, 0.0, 0.44]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), se3.IDENTITY,
            lambda T, seed: np.zeros(7), clearance_of, np.zeros(3), np.array([0, 0, 1.0]), ActionConfig())
    plan, reason = plan_slide(1, *args, T_base_home=home, slow_clearance=0.15)
    assert reason == "ok"
    via = plan.via_base
    assert via.shape == (2, 7)
    pre = np.array([0.55, 0.0, 0.44 + plan.standoff + TRANSIT_BACKOFF])
    np.testing.assert_allclose(via[1, :3], pre, atol=1e-9)
    assert via[0, 0] < 0.3 and abs(via[0, 2] - pre[2]) < 1e-9  # in front of the shelf, at the start's height
    # slow from where the way first comes within 15 cm of a board: at least the stretch under it
    assert 0.35 <= plan.slow_distance < 0.35 + 0.25 + 0.46
    # with no route that stays clear (the boards closer together), nothing is planned
    boards[1] = (np.array([0.3, -0.4, 0.60]), np.array([0.8, 0.4, 0.62]))
    plan, reason = plan_slide(1, *args, T_base_home=home, slow_clearance=0.15)
    assert plan is None and reason in ("approach blocked", "transit blocked")


def test_plan_slide_tilts_the_hand_away_from_the_base_when_it_cannot_face_the_surface():
    """A board top 0.5 m in front of the base where a hand square to it does not fit (here: the
    arm check refuses any upright hand): the plan leans the hand away from the base by HAND_TILT
    and refers r to the hand point that then leads downwards."""
    hand = np.array([[0.0, 0.0, 0.1], [0.0, 0.05, 0.08], [0.0, -0.05, 0.08], [0.03, 0.0, 0.0]])  # ee frame
    tip = hand[0]
    upright = {"q": None}

    def ik(T, seed):
        upright["q"] = T[3:]
        return np.zeros(7)

    def arm_clearance_of(qs):  # blocked while the approach axis (ee z) points straight down
        z = se3.quat_rotate(upright["q"], np.array([0, 0, 1.0]))
        return np.full(len(qs), -1.0 if z[2] < -0.99 else 1.0)

    plan, reason = plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]),
                              se3.IDENTITY, ik, lambda T: np.full(len(np.atleast_2d(T)), 1.0), tip,
                              np.array([0, 0, 1.0]), ActionConfig(), arm_clearance_of=arm_clearance_of,
                              hand_points_ee=hand)
    assert reason == "ok"
    z = se3.quat_rotate(plan.quat_base_ee, np.array([0, 0, 1.0]))
    np.testing.assert_allclose(np.arccos(-z[2]), HAND_TILT, atol=1e-6)  # leaning by HAND_TILT ...
    assert z[0] > 0  # ... with the fingers pointing away from the base, the wrist on its side
    lowest = hand[np.argmin(se3.quat_rotate(plan.quat_base_ee, hand)[:, 2])]
    np.testing.assert_array_equal(plan.lead_ee, lowest)
    # without the hand's shape the planner does not tilt, and finds nothing
    plan, reason = plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]),
                              se3.IDENTITY, ik, lambda T: np.full(len(np.atleast_2d(T)), 1.0), tip,
                              np.array([0, 0, 1.0]), ActionConfig(), arm_clearance_of=arm_clearance_of)
    assert plan is None and reason == "arm blocked"


def test_plan_slide_ends_the_slide_before_the_arm_would_meet_the_object():
    """The hand slides along +y on a board top; something the arm's links would meet lies ahead
    (here: wherever the posture has gone `wall` m along the slide). The slide ends a centimetre
    before it, and where that leaves less than 2 cm, the candidate is not planned. (The UR5's
    wrist_2_link met the workcell's box mid-slide, at 20 N, under an estimate 3 mm off.)"""
    def ik(T, seed):  # a posture that is the hand's position
        return np.concatenate([T[:3], np.zeros(4)])

    def plan(wall):
        arm = None if wall is None else (lambda qs: np.where(qs[:, 1] < wall, 1.0, -1.0))
        return plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), se3.IDENTITY,
                          ik, lambda T: np.full(len(np.atleast_2d(T)), 1.0), np.zeros(3), np.array([0, 0, 1.0]),
                          ActionConfig(), arm_clearance_of=arm)

    assert plan(None)[0].max_slide == pytest.approx(ActionConfig().max_slide)
    cmd, reason = plan(0.05)
    assert reason == "ok" and 0.03 <= cmd.max_slide < 0.05 - 0.009
    assert plan(0.02) == (None, "arm blocked on the slide")


def test_spread_poses_carry_the_covariance_and_the_least_clearance_is_its_ellipsoids_minimum():
    """The 12 poses about the estimate are +-3 standard deviations along axes that hold the
    covariance (sum v v^T / 18 = covariance). For a clearance linear in the pose error the least
    clearance is exactly its minimum over the 3-sigma ellipsoid, c0 - 3 sqrt(a^T C a); for one
    that is not (an edge: c0 - |a . v|) it is no more than the poses' own minimum."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6)) * np.array([0.02] * 3 + [0.05] * 3)
    cov = A @ A.T
    T = se3.pose_from_xyz_rpy([0.3, -0.2, 0.7, 0.1, -0.05, 0.4])
    poses = spread_poses(T, cov)
    assert poses.shape == (13, 7)
    np.testing.assert_allclose(poses[0], T)
    v = se3.relative_6vec(T, poses[1:])
    np.testing.assert_allclose(v[:6], -v[6:], atol=1e-12)
    np.testing.assert_allclose(v.T @ v / 18.0, cov, atol=1e-12)
    a = rng.normal(size=(6, 4))  # four places, each with its own gradient
    c0 = np.array([0.1, 0.2, 0.05, 0.3])
    linear = np.concatenate([c0[None], c0 + v @ a])
    np.testing.assert_allclose(least_clearance(linear), c0 - 3.0 * np.sqrt(np.einsum("ik,ij,jk->k", a, cov, a)),
                               atol=1e-12)
    edge = np.concatenate([c0[None], c0 - np.abs(v @ a)])
    np.testing.assert_allclose(least_clearance(edge), edge.min(axis=0))
    np.testing.assert_array_equal(least_clearance(linear[:1]), c0)  # no covariance: the estimate's


def test_the_approach_starts_nearer_a_face_the_estimate_is_sure_of():
    """A table top (z = 0.3, base frame = world) under an estimate sure of its height (1 mm) but
    not of where it is across (5 cm): the approach starts slow_clearance plus ~3 mm above it, and
    the transit goes fast all the way but its last TRANSIT_SETTLE. Unsure of the height too
    (5 cm), the approach starts at the full standoff and the transit slows down where 3 sigma
    of the top come within slow_clearance."""
    home = np.array([0.2, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])

    def clearance_under(T_world_base, G):  # (P, K): the hand as its frame origin, over an endless top
        return se3.transform_points(T_world_base[:, None, :], np.atleast_2d(G)[None, :, :3])[..., 2] - 0.3

    config = ActionConfig()
    plans = {}
    for name, std in (("sure", [0.05, 0.05, 0.001, 0.0, 0.0, 0.0]), ("unsure", [0.05, 0.05, 0.05, 0.0, 0.0, 0.0])):
        spread = spread_poses(se3.IDENTITY, np.diag(std) ** 2)
        plan, reason = plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                                  se3.IDENTITY, lambda T, seed: np.zeros(7),
                                  lambda G: clearance_under(se3.IDENTITY[None], G)[0], np.zeros(3),
                                  np.array([0, 0, 1.0]), config, T_base_home=home,
                                  slow_clearance=config.slow_clearance,
                                  least_clearance_of=lambda G, qs: least_clearance(clearance_under(spread, G)))
        assert reason == "ok", name
        plans[name] = plan
    assert plans["sure"].standoff == pytest.approx(config.slow_clearance + 0.005)  # 5.3 cm, in 5 mm steps
    assert plans["sure"].slow_distance == TRANSIT_SETTLE
    assert plans["unsure"].standoff == config.standoff
    # slow from 5 + 15 cm above the top: the last 20 - 12 cm of the way down to the start
    assert plans["unsure"].slow_distance == pytest.approx(0.08, abs=0.03)
    assert MIN_STANDOFF < plans["sure"].standoff < plans["unsure"].standoff


def test_plan_slide_keeps_the_hand_out_of_the_robots_own_base():
    """The near face of a table 15 cm in front of the base, touched horizontally: the standoff puts
    the hand into the robot's own base column (on franky-sim the hand hit link0 there and the joint
    torques read it as a touch). The same face 45 cm out is planned."""
    hand = np.array([[0.0, 0.0, 0.1], [0.0, 0.05, 0.08], [0.0, -0.05, 0.08], [0.0, 0.0, -0.05]])
    tip = np.array([0.0, 0.0, 0.1])
    free = lambda T: np.full(len(np.atleast_2d(T)), 1.0)  # noqa: E731
    for x, expected in ((0.15, "the hand would hit the robot's own base"), (0.45, "ok")):
        plan, reason = plan_slide(1, np.array([x, 0.1, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]),
                                  se3.IDENTITY, lambda T, seed: np.zeros(7), free, tip, np.array([0, 0, 1.0]),
                                  ActionConfig(), hand_points_ee=hand)
        assert reason == expected, (x, reason)


def test_planning_falls_back_to_poses_drawn_from_the_spread():
    """Nothing feasible under the mean: poses drawn from N(mean, covariance) are tried, the
    first with a feasible candidate plans; without a covariance, or when none has one, the
    planner's error stands."""
    from selfcal_core.calibrate import FALLBACK_POSES, plan_with_fallback

    mean = se3.pose_from_xyz_rpy([0.5, 0.0, 0.3, 0.0, 0.0, 0.2])
    cov = np.diag([0.05, 0.05, 0.05, 0.1, 0.1, 0.1]) ** 2
    seen = []

    def plan_under(T, tries, among):  # feasible only where the base is 2 cm further along x
        assert (among is not None) == bool(seen)  # the estimate first, then each drawn pose, among them all
        assert among is None or any(np.array_equal(T, p) for p in among)
        seen.append((T, tries))
        if T[0] < mean[0] + 0.02:
            raise RuntimeError("no feasible contact candidate found")
        return 7, T

    i, T = plan_with_fallback(plan_under, mean, cov, np.random.default_rng(0))
    assert i == 7 and T[0] >= mean[0] + 0.02 and seen[0][0] is mean and seen[0][1] == 400
    offsets = se3.relative_6vec(mean, np.stack([t for t, _ in seen[1:]]))
    assert 1 <= len(offsets) <= FALLBACK_POSES and np.all(np.abs(offsets[:, 3:]) < 0.5)  # drawn near the mean
    seen.clear()
    with pytest.raises(RuntimeError, match="no feasible"):
        plan_with_fallback(plan_under, mean, None, np.random.default_rng(0))
    seen.clear()
    with pytest.raises(RuntimeError, match=f"nor under {FALLBACK_POSES} poses"):
        plan_with_fallback(lambda T, tries, among: plan_under(mean, tries, None if among is None else [mean]),
                           mean, cov, np.random.default_rng(0))
    # poses the particles hold, where given, instead of the Gaussian's: in their order
    drawn = np.stack([se3.compose(mean, se3.pose([dx, 0.0, 0.0], [0, 0, 0, 1])) for dx in (0.01, 0.03, 0.05)])
    seen.clear()
    i, T = plan_with_fallback(plan_under, mean, cov, np.random.default_rng(0), drawn=drawn)
    assert np.array_equal([t for t, _ in seen[1:]], drawn[:2]) and np.array_equal(T, drawn[1])


def test_the_poses_drawn_for_the_fallback_are_the_filters_particles(ur5_at_the_table):
    from selfcal_core.calibrate import FALLBACK_POSES, Estimator

    _, setup, T = ur5_at_the_table
    estimator = Estimator(setup, T, 0)
    for _ in range(2):  # the prior's, then an update's (a miss far above the table)
        particles = estimator.pf.particles_numpy()
        assert estimator.drawn.shape == (FALLBACK_POSES, 7)
        assert all(np.any(np.all(particles == p, axis=1)) for p in estimator.drawn)
        assert len(np.unique(estimator.drawn, axis=0)) > 1
        estimator.update(1, np.tile(se3.pose([0.5, 0.0, 1.5], [0, 0, 0, 1]), (3, 1)), np.zeros(3, dtype=np.int32))


def test_a_plan_under_a_drawn_pose_keeps_the_spread_about_the_estimate(monkeypatch, ur5_at_the_table):
    """Where nothing is feasible under the estimate and the planner plans under a pose drawn
    from its spread, the poses that decide where the way goes slowly and whether an arm link
    meets the object first stay those about the estimate: about the drawn pose (1-2 sigma off)
    they left the UR5's upper arm to hit the table at 33.9 N, fast (benchmarks/ACCURACY.md). The
    arm stays clear under every drawn pose (under a drawn particle, with the arm checked under
    it alone, the upper arm hit the table at 45.8 N), and the way goes slowly from where any of
    them brings the hand or the arm within actions.slow_clearance."""
    from selfcal_core import calibrate
    from selfcal_core.actions import command_route
    from selfcal_core.calibrate import Planner

    _, setup, T = ur5_at_the_table
    cov = np.diag([0.03, 0.03, 0.03, 0.03, 0.03, 0.03]) ** 2
    planner = Planner(setup, 1)
    spread_about, planned_under = [], []
    spread_poses, plan = calibrate.spread_poses, planner._plan

    def recording_spread(T_world_base, covariance):
        spread_about.append(np.array(T_world_base))
        return spread_poses(T_world_base, covariance)

    def nothing_under_the_estimate(est, *args, **kwargs):
        planned_under.append(np.array(est))
        if np.allclose(est, T):
            raise RuntimeError("no feasible contact candidate found")
        return plan(est, *args, **kwargs)

    monkeypatch.setattr(calibrate, "spread_poses", recording_spread)
    monkeypatch.setattr(planner, "_plan", nothing_under_the_estimate)
    # the particles drawn: one 1 cm off the estimate, the rest with the table 6 to 12 cm nearer
    drawn = np.stack([se3.compose(T, se3.pose(d, [0, 0, 0, 1]))
                      for d in ([0.01, 0, 0], [0.06, 0, 0], [0, 0.08, 0], [0, -0.10, -0.06], [-0.12, 0, 0])])
    _, cmd = planner.handle(T, cov, tries=50, drawn=drawn)
    assert len(planned_under) >= 2 and any(np.allclose(planned_under[-1], p) for p in drawn)  # under a drawn pose
    assert spread_about and all(np.allclose(p, T) for p in spread_about)
    # from home (no hop), the arm clear under every drawn pose
    route = command_route(setup.robot, cmd)
    assert cmd.hop_from == 0
    arm = np.stack([setup.robot.arm_points_base(q) for q in route])  # (K, P, 3)
    arm_gaps = setup.model.field_samples(drawn, arm.reshape(-1, 3)).reshape(len(drawn), *arm.shape[:2]).min(axis=2)
    assert np.all(arm_gaps >= setup.config.actions.clearance)
    # slowly from the first place where a pose of the spread about the estimate or a drawn one
    # puts the hand or the arm near, to the start
    hands = setup.robot.fk(route)
    spread = spread_poses(T, cov)
    spread_arm = setup.model.field_samples(spread, arm.reshape(-1, 3)).reshape(len(spread), *arm.shape[:2]).min(axis=2)
    gaps = np.minimum.reduce([least_clearance(setup.model.distances(spread, hands)), least_clearance(spread_arm),
                              setup.model.distances(drawn, hands).min(axis=0), arm_gaps.min(axis=0)])
    near = np.nonzero(gaps < setup.config.actions.slow_clearance)[0]
    hand_travel = np.linalg.norm(np.diff(hands[near[0]:, :3], axis=0), axis=1).sum() if len(near) else 0.0
    assert cmd.slow_distance >= hand_travel - 1e-9


def test_an_action_that_would_outlast_the_drivers_time_limit_is_not_planned(ur5_at_the_table):
    """The driver aborts an action that takes longer than mujoco.max_action_time: the planner
    does not plan one (its estimate: the way in, the approach to the overshoot's end, the slide)."""
    from selfcal_core.calibrate import Planner

    cfg, setup, T = ur5_at_the_table
    # the first feasible candidate, so that both planners solve its IK with the same draws
    cfg = dataclasses.replace(cfg, actions=dataclasses.replace(cfg.actions, rate_among=1))
    setup = dataclasses.replace(setup, config=cfg)
    cov = np.diag([0.005] * 3 + [0.005] * 3) ** 2
    i, cmd = Planner(setup, 1).handle(T, cov, fallback=False)
    planner = Planner(setup, 1)
    took = planner._duration(cmd)
    mj = cfg.mujoco
    assert took > (cmd.standoff + cmd.overshoot) / mj.approach_speed + cmd.max_slide / mj.slide_speed
    short = dataclasses.replace(cfg, mujoco=dataclasses.replace(mj, max_action_time=0.9 * took))
    with pytest.raises(RuntimeError, match="slower than mujoco.max_action_time"):
        Planner(dataclasses.replace(setup, config=short), 1).handle(T, cov, tries=1, only=np.arange(len(
            setup.candidates.r)) == i, fallback=False)


def test_the_approach_posture_follows_the_line_from_the_start_and_never_jumps_branches():
    """The contact posture is reached from the start posture along the approach's line; where
    only another IK branch reaches it (a solver that jumps), there is none, rather than a posture
    the impedance would swing the arm across to during the approach."""
    from selfcal_core.actions import approach_posture
    from selfcal_core.config import RobotConfig
    from selfcal_core.robot import RobotModel

    robot = RobotModel.load(RobotConfig())
    T_start = robot.fk(robot.q_neutral)
    T_contact = np.concatenate([T_start[:3] + [0.0, 0.0, -0.12], T_start[3:]])
    ik = lambda T, seed: robot.ik(T, seed, restarts=0)  # noqa: E731
    q = approach_posture(ik, T_start, T_contact, robot.q_neutral)
    np.testing.assert_allclose(robot.fk(q)[:3], T_contact[:3], atol=1e-4)
    assert np.max(np.abs(q - robot.q_neutral)) < 0.5
    flipped = lambda T, seed: None if seed is None else robot.ik(T, seed, restarts=0) + np.where(  # noqa: E731
        np.linalg.norm(T[:3] - T_start[:3]) > 0.05, 1.0, 0.0)
    assert approach_posture(flipped, T_start, T_contact, robot.q_neutral) is None


def test_a_joint_space_transit_takes_the_posture_with_the_shortest_way_from_home():
    """Where no Cartesian line from home reaches a start beside the base (Panda, the table's near
    face from the side: the forearm at joint 4's limit), the joint-space way goes to the posture of
    least travel of the arm's fastest point among the IK solutions, not the planner's first solve,
    and the driver finds the same one again."""
    from selfcal_core.actions import joint_space_way, joint_travel, resample_joints, transit_joint_path
    from selfcal_core.config import RobotConfig
    from selfcal_core.robot import RobotModel

    robot = RobotModel.load(RobotConfig())
    home = robot.q_neutral
    # a table run's first solve of such a start: 2.1 m of travel for 0.76 m of straight line
    q_first = np.clip(home + np.array([-1.86, -0.19, -2.67, 0.06, -1.58, -0.3, -0.34]), robot.q_lower, robot.q_upper)
    T_start = robot.fk(q_first)
    waypoints = [robot.T_base_home, T_start]
    travel = lambda way: joint_travel(robot, resample_joints(way)).sum()  # noqa: E731
    way = joint_space_way(robot, waypoints, q_first)
    np.testing.assert_allclose(robot.fk(way[-1]), T_start, atol=1e-4)
    assert travel(way) < 0.7 * travel(np.stack([home, q_first])), (travel(way), travel(np.stack([home, q_first])))
    np.testing.assert_array_equal(joint_space_way(robot, waypoints, q_first), way)
    np.testing.assert_array_equal(transit_joint_path(robot, waypoints, q_first), resample_joints(way))
    far = np.concatenate([[3.0, 0.0, 0.0], T_start[3:]])
    assert joint_space_way(robot, [robot.T_base_home, far], None) is None  # out of reach


@pytest.fixture(scope="module")
def ur5_at_the_table():
    """(config, Setup, T_world_base) of the UR5 at the table, M = 1000 on a 4 mm SDF."""
    from selfcal_core.calibrate import prepare
    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.environment import load_environment
    from selfcal_core.objects import BUILTIN_OBJECTS
    from selfcal_core.robot import RobotModel

    cfg = load_config(None, {**ROBOT_PRESETS["ur5"], "filter.particles": 1000, "sdf.resolution": 0.004})
    T = BUILTIN_OBJECTS["table"].default_T_world_base
    return cfg, prepare(cfg, load_environment([("table", se3.IDENTITY)]), RobotModel.load(cfg.robot), T), T


@pytest.mark.slow
def test_a_touch_whose_arm_would_meet_an_uncertain_table_first_is_not_planned(ur5_at_the_table):
    """The UR5 touches the table's side just below its top edge, the wrist over the top. Sure of
    the table, the planner plans such a touch; unsure of its height by 3 cm it does not, and says
    why ("the arm may touch first"): in MuJoCo, with the table 9 cm higher (3 sigma), that command
    ends in the arm's collision reflex before the hand touches anything."""
    from selfcal_core.calibrate import Planner
    from selfcal_core.drivers.mujoco import MujocoTouchDriver
    from selfcal_core.types import OutcomeKind

    cfg, setup, T = ur5_at_the_table
    env, robot = setup.env, setup.robot
    c = setup.candidates
    sure, unsure = np.eye(6) * 1e-6, np.diag([1e-6, 1e-6, 0.03**2, 1e-6, 1e-6, 1e-6])

    def plan(i, covariance):  # (command or None, why none)
        only = np.zeros(len(c.r), dtype=bool)
        only[i] = True
        try:
            return Planner(setup, 1).handle(T, covariance, only=only, tries=1, fallback=False)[1], ""
        except RuntimeError as exc:
            return None, str(exc)

    found = None
    for i in np.nonzero((np.abs(c.n[:, 2]) < 0.1) & (c.r[:, 2] > 0.70))[0]:
        cmd, _ = plan(i, sure)
        if cmd is not None:
            none, why = plan(i, unsure)
            if none is None and why.endswith("checking 1 of 1 within reach (1 the arm may touch first)"):
                found = cmd
                break
    assert found is not None
    raised = se3.compose(se3.pose([0.0, 0.0, -0.09], [0, 0, 0, 1]), T)  # the base 9 cm lower: the table higher
    driver = MujocoTouchDriver(robot, env, raised, cfg.mujoco, cfg.contact, cfg.sdf, seed=1)
    events = driver.execute(found)
    assert events.outcome.kind == OutcomeKind.ABORTED and "arm collision" in events.outcome.reason
    assert events.contact.sum() == 0



def test_the_approach_is_checked_from_where_the_transit_ends():
    """A redundant arm (the xArm 7) may end its transit in another posture than the planner's IK
    solution at the start, and the driver approaches from there: where the approach cannot be
    followed from that posture, the candidate is not planned."""
    def ik(T, seed):  # from the posture marked 9 no line can be followed
        return None if seed is not None and seed[0] == 9.0 else np.zeros(7)

    def transit_path_of(end):
        def path(way, q_start):
            qs = np.stack([np.zeros(7), end])
            return qs, np.stack([way[0], way[-1]])
        return path

    def plan(end):
        return plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), se3.IDENTITY, ik,
                          lambda T: np.full(len(np.atleast_2d(T)), 1.0), np.zeros(3), np.array([0, 0, 1.0]),
                          ActionConfig(), T_base_home=se3.pose([0.3, 0.0, 0.5], [1.0, 0, 0, 0]),
                          transit_path_of=transit_path_of(end))

    assert plan(np.zeros(7))[1] == "ok"  # it ends where the planner solved the start
    elsewhere = np.zeros(7)
    elsewhere[0] = 9.0
    assert plan(elsewhere) == (None, "contact unreachable from the transit's end")


def test_no_touch_is_planned_whose_approach_cannot_go_on_to_the_overshoots_end():
    """Where the object is not where the estimate has it, the approach goes on past the contact
    to the overshoot's end: an arm that would reach a joint limit on the way is not sent there
    (the MuJoCo Panda aborted such an approach at joint 3's limit)."""
    def ik(depth):
        return lambda T, seed: None if T[2] < 0.3 - depth else np.zeros(7)

    def plan(depth):
        return plan_slide(1, np.array([0.5, 0.0, 0.3]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), se3.IDENTITY,
                          ik(depth), lambda T: np.full(len(np.atleast_2d(T)), 1.0), np.zeros(3),
                          np.array([0, 0, 1.0]), ActionConfig())

    assert plan(ActionConfig().overshoot + 0.01)[1] == "ok"
    assert plan(0.5 * ActionConfig().overshoot) == (None, "a joint limit before the overshoot's end")


def test_a_slide_goes_slowly_from_where_an_uncertain_estimate_may_put_something_in_its_way():
    """The slide's slow stretch: from where something the hand would run into lies ahead within
    the estimate's reach across the face. Here a wall across the slide's way, or a post beside
    it, on a floor at z = 0, the hand a point."""
    from selfcal_core.actions import SLIDE_REACH_CAP, slide_slow_stretch
    from selfcal_core.types import SlideCommand

    cmd = SlideCommand(1, np.zeros(3), np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0.0, 0, 0, 1]),
                       0.12, 0.2, 0.08, 0.01)

    def wall(x):  # clearance of hand poses (K, 7): the floor below, a wall across x
        return lambda T: np.minimum(T[:, 2], x - T[:, 0])

    def post(x, y, radius):  # a post standing on the floor
        return lambda T: np.minimum(T[:, 2], np.hypot(T[:, 0] - x, T[:, 1] - y) - radius)

    tip = np.zeros(3)
    assert slide_slow_stretch(cmd, 0.0, wall(0.10), tip) == 0.0  # sure of the estimate
    assert slide_slow_stretch(cmd, 0.03, wall(0.14), tip) == 0.0  # the wall out of reach
    assert slide_slow_stretch(cmd, 0.03, wall(0.10), tip) == pytest.approx(0.01, abs=0.002)
    assert slide_slow_stretch(cmd, 0.05, wall(0.10), tip) == pytest.approx(0.03, abs=0.002)
    assert slide_slow_stretch(cmd, 0.05, wall(0.04), tip) == pytest.approx(0.08)  # from its start
    assert slide_slow_stretch(cmd, 2 * SLIDE_REACH_CAP, wall(10.0), tip) == cmd.max_slide  # too unsure
    # a post 3 cm beside the way: within a reach of 3 cm, 2.2 cm before it along the slide
    assert slide_slow_stretch(cmd, 0.01, post(0.05, 0.03, 0.01), tip) == 0.0
    assert slide_slow_stretch(cmd, 0.03, post(0.05, 0.03, 0.01), tip) == pytest.approx(0.08 - 0.05 + 0.0224,
                                                                                     abs=0.002)
    # the floor alone, the hand 5 mm above it, is nothing in the way
    assert slide_slow_stretch(cmd, 0.05, lambda T: T[:, 2], tip) == 0.0


def test_the_planner_slows_the_slides_of_an_unsure_estimate_only(ur5_at_the_table):
    """The planner's commands carry the slow stretch of their slide (actions.slide_slow_stretch
    at three standard deviations): none on the bare table for a sure estimate, all of it for one
    unsure by 8 cm (past SLIDE_REACH_CAP), and the time the action is reckoned to take counts it
    at the slow speed."""
    from selfcal_core.calibrate import Planner

    cfg, setup, T = ur5_at_the_table
    mj = cfg.mujoco
    sure, unsure = (Planner(setup, 1).handle(T, np.eye(6) * std**2, tries=50)[1] for std in (0.001, 0.08))
    assert sure.slow_slide == 0.0 and unsure.slow_slide == unsure.max_slide
    planner = Planner(setup, 1)
    slowed = planner._duration(unsure) - planner._duration(dataclasses.replace(unsure, slow_slide=0.0))
    assert slowed == pytest.approx(unsure.max_slide * (1 / mj.slide_near_speed - 1 / mj.slide_speed))


def test_validation_touches_go_where_a_face_goes_on_around_them_even_on_thin_bars():
    """A 20 x 20 cm face keeps its places at the widest margin; a 3.2 cm bar has none there, and
    its checks go at the next margin that leaves CHECK_PLACES places (a wine rack's slats)."""
    import trimesh
    from selfcal_core.environment import Environment

    z = np.linspace(-0.15, 0.15, 30)
    for width, margin in ((0.2, CHECK_MARGINS[0]), (0.032, CHECK_MARGINS[1])):
        env = Environment(trimesh.creation.box(extents=(width, width, 0.4)), "bar")
        r = np.stack([np.full_like(z, width / 2), np.zeros_like(z), z], axis=1)
        c = Candidates(r, np.tile([1.0, 0, 0], (len(z), 1)), np.zeros(len(z), dtype=int), r.mean(axis=0)[None])
        places = check_places(env, c)
        assert places.sum() >= CHECK_PLACES
        np.testing.assert_array_equal(places, interior_candidates(env, c, margin))
        if width < 0.05:
            assert not interior_candidates(env, c, CHECK_MARGINS[0]).any()
