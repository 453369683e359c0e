import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from selfcal_core import se3

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
unit_quat = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1).map(
    lambda q: q / np.linalg.norm(q)
)
poses = st.builds(se3.pose, vec3, unit_quat)
# Rotation vectors with angle up to just below pi, and tiny ones, so both series branches run.
rotvec = st.one_of(
    arrays(np.float64, 3, elements=st.floats(-1e-7, 1e-7)),
    arrays(np.float64, 3, elements=st.floats(-1.8, 1.8)).filter(lambda w: np.linalg.norm(w) < np.pi - 1e-6),
)


def same_pose(a, b, atol=1e-9):
    """Poses equal up to the quaternion's sign."""
    a, b = np.asarray(a), np.asarray(b)
    if not np.allclose(a[..., :3], b[..., :3], atol=atol):
        return False
    return np.allclose(np.abs(np.sum(a[..., 3:] * b[..., 3:], axis=-1)), 1.0, atol=atol)


@given(poses, poses, poses)
def test_compose_is_associative_and_matches_matrices(a, b, c):
    assert same_pose(se3.compose(se3.compose(a, b), c), se3.compose(a, se3.compose(b, c)))
    np.testing.assert_allclose(se3.as_matrix(se3.compose(a, b)), se3.as_matrix(a) @ se3.as_matrix(b), atol=1e-9)


@given(poses)
def test_inverse_composes_to_identity(a):
    assert same_pose(se3.compose(a, se3.inverse(a)), se3.IDENTITY)
    assert same_pose(se3.compose(se3.inverse(a), a), se3.IDENTITY)


@given(poses, vec3)
def test_transform_points_matches_matrix(a, p):
    M = se3.as_matrix(a)
    np.testing.assert_allclose(se3.transform_points(a, p), M[:3, :3] @ p + M[:3, 3], atol=1e-9)


@given(poses)
def test_matrix_roundtrip(a):
    assert same_pose(se3.from_matrix(se3.as_matrix(a)), a)


@given(rotvec)
def test_so3_log_inverts_exp(w):
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(w)), w, atol=1e-9)


@given(vec3, rotvec)
def test_se3_log_inverts_exp(rho, w):
    xi = np.concatenate([rho, w])
    np.testing.assert_allclose(se3.se3_log(se3.se3_exp(xi)), xi, atol=1e-8)


def test_so3_log_near_pi_picks_the_short_way():
    axis = np.array([0.0, 0.6, 0.8])
    for angle in [np.pi - 1e-9, np.pi, np.pi + 1e-3]:
        w = se3.so3_log(se3.so3_exp(axis * angle))
        assert np.linalg.norm(w) <= np.pi + 1e-12
        assert np.isclose(abs(w @ axis), min(angle, 2 * np.pi - angle), atol=1e-6)


def test_se3_exp_first_order_matches_twist():
    xi = np.array([1e-8, -2e-8, 3e-8, 1e-8, 2e-8, -1e-8])
    T = se3.se3_exp(xi)
    np.testing.assert_allclose(T[:3], xi[:3], atol=1e-15)
    np.testing.assert_allclose(2 * T[3:6], xi[3:], atol=1e-15)


@given(arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)).filter(lambda r: abs(r[1]) < 1.5))
def test_rpy_roundtrip(rpy):
    q = se3.quat_from_rpy(rpy)
    back = se3.rpy_from_quat(q)
    assert same_pose(se3.pose([0, 0, 0], se3.quat_from_rpy(back)), se3.pose([0, 0, 0], q))


def test_rpy_convention_is_z_y_x():
    r, p, y = 0.3, -0.2, 1.1
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    M = se3.as_matrix(se3.pose_from_xyz_rpy([0, 0, 0, r, p, y]))
    np.testing.assert_allclose(M[:3, :3], Rz @ Ry @ Rx, atol=1e-12)


@given(poses, vec3.map(lambda v: v * 0.01), arrays(np.float64, 3, elements=st.floats(-0.01, 0.01)))
def test_relative_6vec_is_local_even_at_large_absolute_angles(ref, dt, drpy):
    T = se3.compose(ref, se3.pose_from_xyz_rpy(np.concatenate([dt, drpy])))
    np.testing.assert_allclose(se3.relative_6vec(ref, T), np.concatenate([dt, drpy]), atol=1e-9)


@settings(max_examples=30)
@given(poses)
def test_weighted_mean_recovers_center_of_symmetric_set(center):
    rng = np.random.default_rng(0)
    d = rng.normal(scale=0.05, size=(500, 6))
    d = np.concatenate([d, -d])  # symmetric offsets around the center
    T = se3.compose(center, se3.pose_from_xyz_rpy(d))
    # flip half of the quaternion signs: the mean must not care
    T[::2, 3:] *= -1
    mean = se3.weighted_mean(T)
    assert se3.geodesic_angle(mean[3:], center[3:]) < 2e-3
    assert np.linalg.norm(mean[:3] - center[:3]) < 2e-3 * (1 + np.linalg.norm(center[:3]))


def test_weighted_mean_respects_weights():
    a = se3.pose_from_xyz_rpy([0, 0, 0, 0, 0, 0])
    b = se3.pose_from_xyz_rpy([1, 0, 0, 0, 0, 0.4])
    m = se3.weighted_mean(np.stack([a, b]), np.array([1.0, 3.0]))
    np.testing.assert_allclose(m[:3], [0.75, 0, 0], atol=1e-12)
    # The chordal (Markley) mean of two rotations sits within a few mrad of the angle-weighted one.
    np.testing.assert_allclose(se3.xyz_rpy_from_pose(m)[5], 0.3, atol=3e-3)


def test_tangent_variance_matches_sampling_spread_near_pi():
    rng = np.random.default_rng(1)
    std = np.array([0.01, 0.02, 0.03, 0.01, 0.02, 0.005])
    center = se3.pose_from_xyz_rpy([0.5, -0.2, 0.3, 3.1, 0.0, -3.1])  # Euler angles near the wrap
    T = se3.compose(center, se3.pose_from_xyz_rpy(rng.normal(size=(20000, 6)) * std))
    var = se3.tangent_variance(T)
    np.testing.assert_allclose(np.sqrt(var), std, rtol=0.05)


def test_geodesic_angle_small_and_large():
    q0 = se3.quat_from_rpy([0, 0, 0])
    assert np.isclose(se3.geodesic_angle(q0, se3.quat_from_rpy([0, 0, 1e-7])), 1e-7, rtol=1e-6)
    assert np.isclose(se3.geodesic_angle(q0, -se3.quat_from_rpy([0, 0, 3.0])), 3.0)


@pytest.mark.parametrize("offset", [0.0, 1e-12, 1e-9, 1e-6, 1e-3])
def test_rpy_gives_the_rotation_back_at_and_near_the_pitch_singularity(offset):
    """At pitch = +-pi/2 roll and yaw are not unique; the angles must still give the rotation
    back (hypothesis found the export's URDF rpy 2 off for the 180-degree turn about (1, 0, 1))."""
    rng = np.random.default_rng(3)
    for sign in (1.0, -1.0):
        for roll, yaw in rng.uniform(-np.pi, np.pi, size=(20, 2)):
            q = se3.quat_from_rpy(np.array([roll, sign * (np.pi / 2 - offset), yaw]))
            back = se3.quat_from_rpy(se3.rpy_from_quat(q))
            R = se3.as_matrix(np.concatenate([np.zeros(3), q]))[:3, :3]
            R_back = se3.as_matrix(np.concatenate([np.zeros(3), back]))[:3, :3]
            np.testing.assert_allclose(R_back, R, atol=1e-12)
    q = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)
    R_back = se3.as_matrix(np.concatenate([np.zeros(3), se3.quat_from_rpy(se3.rpy_from_quat(q))]))[:3, :3]
    np.testing.assert_allclose(R_back, se3.as_matrix(np.concatenate([np.zeros(3), q]))[:3, :3], atol=1e-12)
