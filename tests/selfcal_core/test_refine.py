"""refine: from a perturbed start the least-squares fit finds the pose the contacts lie on, a few
bad contacts do not pull it, and it stays inside its box."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.cloud import EndEffectorCloud
from selfcal_core.config import FilterConfig, RefineConfig
from selfcal_core.environment import Environment
from selfcal_core.particle_filter import FilterModel
from selfcal_core.refine import refine_pose

CENTER, HALF = np.array([0.6, 0.1, 0.25]), np.array([0.3, 0.2, 0.05])
T_TRUE = se3.pose_from_xyz_rpy([0.02, -0.01, 0.03, 0.01, -0.02, 0.05])


@pytest.fixture(scope="module")
def box_model():
    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.apply_translation(CENTER)
    return FilterModel(None, EndEffectorCloud.from_points(np.zeros((1, 3))), FilterConfig(), "cpu",
                       env=Environment(mesh, "box"))


def _record(points_world: np.ndarray, contact: np.ndarray, action: int = 0):
    """Events with the hand's point at points_world (C, 3), seen from the true base."""
    p_base = se3.transform_points(se3.inverse(T_TRUE), points_world)
    G = np.concatenate([p_base, np.tile([0.0, 0.0, 0.0, 1.0], (len(p_base), 1))], axis=1)
    return SimpleNamespace(action=action, T_base_ee=G, contact=np.asarray(contact, dtype=bool))


def _face_points(rng, n, axis, sign):
    p = CENTER + rng.uniform(-0.9, 0.9, size=(n, 3)) * HALF
    p[:, axis] = CENTER[axis] + sign * HALF[axis]
    return p


def _records(rng, outliers: int = 0):
    pts = np.concatenate([_face_points(rng, 12, 2, 1), _face_points(rng, 12, 0, -1), _face_points(rng, 12, 1, -1)])
    pts[:outliers, 2] += 0.01  # contacts reported 1 cm above the top
    free = _face_points(rng, 8, 2, 1) + [0.0, 0.0, 0.02]  # passes 2 cm above the top
    return [_record(pts, np.ones(len(pts))), _record(free, np.zeros(len(free)), 1)]


def test_refinement_recovers_the_pose_the_contacts_lie_on(box_model):
    records = _records(np.random.default_rng(0))
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.004, -0.003, 0.005, 0.01, -0.008, 0.012]))
    r = refine_pose(box_model, start, records, RefineConfig())
    t, rot = np.linalg.norm(r.T_world_base[:3] - T_TRUE[:3]), se3.geodesic_angle(r.T_world_base[3:], T_TRUE[3:])
    assert t < 2e-4 and rot < 5e-4, (t, rot)
    assert r.rms_before > 2e-3 and r.rms_after < 1e-4 and not r.at_bound
    assert r.contacts == 36 and r.free_events == 8


def test_two_bad_contacts_do_not_pull_the_fit(box_model):
    records = _records(np.random.default_rng(1), outliers=2)
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.003, 0.003, -0.004, 0.0, 0.01, -0.01]))
    r = refine_pose(box_model, start, records, RefineConfig())
    assert np.linalg.norm(r.T_world_base[:3] - T_TRUE[:3]) < 5e-4
    plain = refine_pose(box_model, start, records, RefineConfig(loss_scale=1.0))  # as good as no robust loss
    assert np.linalg.norm(r.T_world_base[:3] - T_TRUE[:3]) < np.linalg.norm(plain.T_world_base[:3] - T_TRUE[:3])


def test_the_fit_stays_in_its_box_and_needs_six_contacts(box_model):
    records = _records(np.random.default_rng(2))
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]))
    r = refine_pose(box_model, start, records, RefineConfig(max_shift_trans=0.01))
    assert r.at_bound and np.all(np.abs(r.shift[:3]) <= 0.01 + 1e-12)
    few = [SimpleNamespace(action=0, T_base_ee=records[0].T_base_ee[:5], contact=np.ones(5, dtype=bool))]
    r = refine_pose(box_model, start, few, RefineConfig())
    assert r.iterations == 0 and np.array_equal(r.T_world_base, start)


def test_refine_config_refuses_bad_values():
    from selfcal_core.config import ConfigError

    with pytest.raises(ConfigError, match="refine.loss_scale"):
        RefineConfig(loss_scale=0.0)
    with pytest.raises(ConfigError, match="refine.enabled"):
        RefineConfig(enabled="yes")


def test_a_refined_estimate_is_what_result_json_reports(box_model):
    """make_result writes the refined pose and the refinement, with or without validation touches."""
    from selfcal_core.calibrate import make_result
    from selfcal_core.config import CalibrationConfig, QualityConfig
    from selfcal_core.quality import assess

    records = _records(np.random.default_rng(5))
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.004, 0.0, -0.003, 0.0, 0.01, 0.0]))
    r = refine_pose(box_model, start, records, RefineConfig())
    quality = assess(box_model, r.T_world_base, np.eye(6) * 1e-6, records, 0.005, QualityConfig(), r)
    res = make_result(CalibrationConfig(), [], start, T_TRUE, False, "max_actions", 1.0, "cpu", 1, quality)
    assert res["refinement"]["filter_estimate"]["xyz"] == start[:3].tolist()
    assert res["estimate"]["xyz"] == r.T_world_base[:3].tolist() and res["translation_error_m"] < 2e-4
    assert "validation" not in res


def test_result_json_counts_the_contacts_off_the_object_at_the_truth(box_model):
    """In simulation result.json says how many contact events were not touches of the object: the
    contacts more than quality.FALSE_CONTACT_M from it at the true pose, whatever the estimate."""
    import dataclasses

    from selfcal_core.calibrate import make_result
    from selfcal_core.config import CalibrationConfig, QualityConfig
    from selfcal_core.quality import FALSE_CONTACT_M, assess, residuals

    records = _records(np.random.default_rng(6), outliers=3)  # 1 cm above the top
    records[0].contact[3] = True
    records[0].T_base_ee[3, 2] += 0.6 * FALSE_CONTACT_M  # within the tolerance: still a touch
    estimate = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]))
    quality = assess(box_model, estimate, np.eye(6) * 1e-6, records, 0.005, QualityConfig())
    res = make_result(CalibrationConfig(), [], estimate, T_TRUE, False, "max_actions", 1.0, "cpu", 1, quality)
    assert "false_contacts" not in res  # no truth was given to the assessment
    truth = dataclasses.replace(quality, truth_residuals=residuals(box_model, T_TRUE, records, QualityConfig()))
    res = make_result(CalibrationConfig(), [], estimate, T_TRUE, False, "max_actions", 1.0, "cpu", 1, truth)
    assert res["false_contacts"] == 3


def test_only_a_run_whose_contacts_constrain_every_direction_is_refined():
    """On the top face alone (x, y and yaw free) the fit would wander as far as its bounds allow:
    assess_run keeps the filter's estimate there, and refines the same start on three faces."""
    from selfcal_core.calibrate import assess_run
    from selfcal_core.config import CalibrationConfig

    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.apply_translation(CENTER)
    env, cloud = Environment(mesh, "box"), EndEffectorCloud.from_points(np.zeros((1, 3)))
    rng = np.random.default_rng(7)
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.004, -0.003, 0.005, 0.01, -0.008, 0.012]))
    top = [_record(_face_points(rng, 24, 2, 1), np.ones(24))]
    faces = _records(rng)
    for records in (top, faces):
        records[-1].estimate, records[-1].covariance = start, np.eye(6) * 1e-6
    one = assess_run(CalibrationConfig(), env, cloud, top)
    assert not one.observability.excited and one.refinement is None
    np.testing.assert_array_equal(one.T_world_base, start)
    three = assess_run(CalibrationConfig(), env, cloud, faces)
    assert three.observability.excited and three.refinement is not None
    assert np.linalg.norm(three.T_world_base[:3] - T_TRUE[:3]) < 2e-4


def test_a_refinement_the_validation_touches_contradict_is_rejected():
    """The validation touches never enter the fit: where they sit where the filter's estimate
    predicts them and 8 mm off the refined pose, the run reports the filter's estimate and says
    why; where they agree with the refined pose, they are judged there."""
    from selfcal_core.calibrate import assess_run
    from selfcal_core.config import CalibrationConfig
    from selfcal_core.validate import Check, Validation

    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.apply_translation(CENTER)
    env, cloud = Environment(mesh, "box"), EndEffectorCloud.from_points(np.zeros((1, 3)))
    rng = np.random.default_rng(3)
    start = se3.compose(T_TRUE, se3.pose_from_xyz_rpy([0.0, 0.0, 0.008, 0.0, 0.0, 0.0]))
    records = _records(rng)
    records[-1].estimate, records[-1].covariance = start, np.eye(6) * 1e-6

    def touches(T_world_base):  # three touches of the top face, as the arm at T_world_base makes them
        p = se3.transform_points(se3.inverse(T_world_base), _face_points(rng, 3, 2, 1))
        return [Check(10 + k, np.zeros(3), "touched", 0.0, 1, k, np.concatenate([p[k], [0.0, 0.0, 0.0, 1.0]]))
                for k in range(3)]

    as_filter = Validation(touches(start))
    kept = assess_run(CalibrationConfig(), env, cloud, records, validation=as_filter)
    assert kept.refinement is not None and "0.80 cm off" in kept.refinement.rejected
    np.testing.assert_array_equal(kept.T_world_base, start)
    assert kept.validation is None and not kept.to_json()["refined"]  # the checks stand as the filter's
    as_truth = Validation(touches(T_TRUE), estimate="filter")
    moved = assess_run(CalibrationConfig(), env, cloud, records, validation=as_truth)
    assert not moved.refinement.rejected and np.linalg.norm(moved.T_world_base[:3] - T_TRUE[:3]) < 2e-4
    assert moved.validation.estimate == "refined" and moved.validation.passed
