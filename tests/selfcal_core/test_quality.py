"""quality: residuals on the exact mesh, the information matrix against a float64 reference,
the weak directions of a flat plate, the words for a direction."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.cloud import EndEffectorCloud
from selfcal_core.config import FilterConfig, QualityConfig
from selfcal_core.environment import Environment
from selfcal_core.particle_filter import FilterModel
from selfcal_core.quality import assess, describe_direction, information_matrix

SIGMA_P = 0.005
# a 0.6 x 0.4 x 0.1 m box whose top is at z = 0.3, in front of the base (world = base here)
CENTER, HALF = np.array([0.6, 0.1, 0.25]), np.array([0.3, 0.2, 0.05])


@pytest.fixture(scope="module")
def box_model():
    mesh = trimesh.creation.box(extents=2 * HALF)
    mesh.apply_translation(CENTER)
    # a one-point hand at the end effector's origin: its distance is the point's
    cloud = EndEffectorCloud.from_points(np.zeros((1, 3)))
    return FilterModel(None, cloud, FilterConfig(), "cpu", env=Environment(mesh, "box"))


def _touches(points: np.ndarray, action: int = 0):
    """A record whose contact events put the hand's point at `points` (C, 3) in the base frame."""
    G = np.concatenate([points, np.tile([0.0, 0.0, 0.0, 1.0], (len(points), 1))], axis=1)
    return SimpleNamespace(action=action, T_base_ee=G, contact=np.ones(len(points), dtype=bool))


def _top(rng, n):
    p = CENTER + rng.uniform(-0.9, 0.9, size=(n, 3)) * HALF
    p[:, 2] = CENTER[2] + HALF[2]
    return p


def _side(rng, n, axis):
    p = CENTER + rng.uniform(-0.9, 0.9, size=(n, 3)) * HALF
    p[:, axis] = CENTER[axis] - HALF[axis]  # the faces that look towards the base
    return p


def _reference_information(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """float64: d = n . (p + omega x p + t) - h about delta = 0 gives g = (n, p x n)."""
    g = np.concatenate([normals, np.cross(points, normals)], axis=1)
    return g.T @ g / SIGMA_P**2


def test_information_matrix_matches_the_plane_reference(box_model):
    rng = np.random.default_rng(0)
    top, side = _top(rng, 20), _side(rng, 20, 0)
    pts = np.concatenate([top, side])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (20, 1)), np.tile([-1.0, 0.0, 0.0], (20, 1))])
    info = information_matrix(box_model, se3.IDENTITY, _touches(pts).T_base_ee, SIGMA_P)
    ref = _reference_information(pts, normals)
    np.testing.assert_allclose(info, ref, atol=1e-3 * np.abs(ref).max())


def test_a_flat_plate_alone_leaves_x_y_and_yaw_unconstrained(box_model):
    rng = np.random.default_rng(1)
    a = assess(box_model, se3.IDENTITY, np.eye(6) * 1e-6, [_touches(_top(rng, 30))], SIGMA_P, QualityConfig())
    obs = a.observability
    assert not obs.excited and len(obs.insufficient) == 3
    for k in obs.insufficient:  # the weak directions lie in x, y and yaw
        assert np.linalg.norm(obs.directions[[2, 3, 4], k]) < 1e-3
    assert not a.trusted and any(w.startswith("insufficient excitation") for w in a.warnings)
    assert a.residuals.ok and a.residuals.max_abs < 1e-4  # the touches themselves are explained


def test_top_and_two_sides_constrain_every_direction(box_model):
    rng = np.random.default_rng(2)
    records = [_touches(_top(rng, 15), 0), _touches(_side(rng, 15, 0), 1), _touches(_side(rng, 15, 1), 2)]
    a = assess(box_model, se3.IDENTITY, np.eye(6) * 1e-6, records, SIGMA_P, QualityConfig())
    assert a.observability.excited and a.trusted, a.warnings
    assert np.all(np.isfinite(a.observability.ratios)) and a.observability.ratios[-1] == pytest.approx(1.0)


def test_an_offset_estimate_shows_in_the_residuals(box_model):
    rng = np.random.default_rng(3)
    records = [_touches(_top(rng, 10), 0), _touches(_side(rng, 10, 0), 4)]
    T_off = se3.pose([0.0, 0.0, 0.01], [0.0, 0.0, 0.0, 1.0])  # 1 cm too high
    a = assess(box_model, T_off, np.eye(6) * 1e-6, records, SIGMA_P, QualityConfig())
    r = a.residuals
    assert r.count == 20 and not r.ok
    np.testing.assert_allclose(r.distance[r.action == 0], 0.01, atol=2e-5)  # gaps above the top
    assert np.all(np.abs(r.distance[r.action == 4]) < 2e-5)  # the side does not see a z offset
    assert r.worst_actions(1)[0][0] == 0
    assert any("residuals" in w for w in a.warnings)
    js = a.to_json()
    assert js["residuals"]["rms_m"] == pytest.approx(np.sqrt(0.5) * 0.01, rel=1e-3) and not js["trusted"]


def test_only_contact_events_count(box_model):
    rec = _touches(_top(np.random.default_rng(4), 6))
    rec.contact[::2] = False
    a = assess(box_model, se3.IDENTITY, np.eye(6), [rec], SIGMA_P, QualityConfig())
    assert a.residuals.count == 3 and a.std == pytest.approx(np.ones(6))


@pytest.mark.parametrize("v, words", [
    ([0, 0, 0, 0, 0, 1], "yaw about z"),
    ([0.9, 0, 0, 0, 0, -0.6], "translation along x with yaw about z"),
    ([0.1, 0.95, 0.2, 0, 0, 0.3], "translation along y"),
])
def test_describe_direction(v, words):
    assert describe_direction(np.array(v, dtype=float)) == words


def test_prior_from_a_result_inflates_its_covariance_and_adds_the_floor():
    from selfcal_core.calibrate import prior_from_result
    from selfcal_core.config import CalibrationConfig

    cfg = CalibrationConfig(prior_inflation=2.0, prior_min_std_trans=0.01, prior_min_std_rot=0.02)
    P = np.diag([1e-6, 4e-6, 9e-6, 1e-6, 1e-6, 1e-6])
    result = {"estimate": {"xyz": [1.0, 2.0, 3.0], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}, "covariance": P.tolist()}
    T, flat = prior_from_result(result, cfg)
    np.testing.assert_array_equal(T, [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.diag(np.reshape(flat, (6, 6))), 4 * np.diag(P) + np.array([1e-4] * 3 + [4e-4] * 3))
    assert cfg.replace(prior_covariance=list(flat)).prior_covariance == flat  # a valid config key
    with pytest.raises(ValueError, match="no estimate with a 6x6 covariance"):
        prior_from_result({"estimate": result["estimate"]}, cfg)
