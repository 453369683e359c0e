"""SE(3) helpers in warp's pose layout, float64 numpy, batched over leading axes.

A pose is an array of shape (..., 7): translation (x, y, z) in metres, then a unit quaternion
(qx, qy, qz, qw) -- the layout of ``wp.transform``. ``compose(T_a_b, T_b_c)`` is ``T_a_c``;
``transform_points(T_a_b, p_b)`` is ``p_a``. Tangent vectors are (rho, omega): translation part
first, rotation part (axis * angle, rad) second.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "IDENTITY",
    "as_matrix",
    "compose",
    "from_matrix",
    "geodesic_angle",
    "inverse",
    "pose",
    "pose_from_xyz_rpy",
    "quat_conjugate",
    "quat_from_rpy",
    "quat_multiply",
    "quat_rotate",
    "relative_6vec",
    "rpy_from_quat",
    "se3_exp",
    "se3_log",
    "so3_exp",
    "so3_log",
    "tangent_covariance",
    "tangent_variance",
    "transform_points",
    "weighted_mean",
    "xyz_rpy_from_pose",
]

IDENTITY = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])

# Below this angle (rad) the series expansions are used instead of the closed forms.
_SMALL_ANGLE = 1e-6


def _as(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def pose(xyz, quat_xyzw) -> np.ndarray:
    """Build pose(s) from translation (..., 3) and quaternion xyzw (..., 4); normalizes the quaternion."""
    xyz, q = _as(xyz), _as(quat_xyzw)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    shape = np.broadcast_shapes(xyz.shape[:-1], q.shape[:-1])
    return np.concatenate([np.broadcast_to(xyz, shape + (3,)), np.broadcast_to(q, shape + (4,))], axis=-1)


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product q1 * q2 of xyzw quaternions (..., 4)."""
    q1, q2 = _as(q1), _as(q2)
    x1, y1, z1, w1 = np.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q) -> np.ndarray:
    """Inverse of unit quaternions (..., 4)."""
    q = _as(q)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross's axis handling costs more than the product for the planner's small arrays
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_rotate(q, v) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q, v = _as(q), _as(v)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def compose(T_a_b, T_b_c) -> np.ndarray:
    """T_a_c = T_a_b * T_b_c."""
    T_a_b, T_b_c = _as(T_a_b), _as(T_b_c)
    t = T_a_b[..., :3] + quat_rotate(T_a_b[..., 3:], T_b_c[..., :3])
    q = quat_multiply(T_a_b[..., 3:], T_b_c[..., 3:])
    return np.concatenate([t, q], axis=-1)


def inverse(T_a_b) -> np.ndarray:
    """T_b_a = T_a_b^-1."""
    T_a_b = _as(T_a_b)
    q_inv = quat_conjugate(T_a_b[..., 3:])
    return np.concatenate([-quat_rotate(q_inv, T_a_b[..., :3]), q_inv], axis=-1)


def transform_points(T_a_b, p_b) -> np.ndarray:
    """p_a = T_a_b * p_b for points (..., 3)."""
    T_a_b = _as(T_a_b)
    return T_a_b[..., :3] + quat_rotate(T_a_b[..., 3:], _as(p_b))


def as_matrix(T) -> np.ndarray:
    """Homogeneous 4x4 matrices (..., 4, 4) of poses (..., 7)."""
    T = _as(T)
    x, y, z, w = np.moveaxis(T[..., 3:], -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(T.shape[:-1] + (3, 3))
    M = np.zeros(T.shape[:-1] + (4, 4))
    M[..., :3, :3] = R
    M[..., :3, 3] = T[..., :3]
    M[..., 3, 3] = 1.0
    return M


def from_matrix(M) -> np.ndarray:
    """Poses (..., 7) from homogeneous (..., 4, 4) or rotation-translation matrices (..., 3, 4)."""
    M = _as(M)
    R = M[..., :3, :3]
    # Shepperd's method, vectorized: pick the numerically largest of the four candidates.
    tr = np.trace(R, axis1=-2, axis2=-1)
    cand = np.stack(
        [1 + 2 * R[..., 0, 0] - tr, 1 + 2 * R[..., 1, 1] - tr, 1 + 2 * R[..., 2, 2] - tr, 1 + tr],
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))
    q = np.empty(R.shape[:-2] + (4,))
    r = R
    qs = [
        np.stack([s, (r[..., 0, 1] + r[..., 1, 0]) / s, (r[..., 0, 2] + r[..., 2, 0]) / s,
                  (r[..., 2, 1] - r[..., 1, 2]) / s], -1),
        np.stack([(r[..., 0, 1] + r[..., 1, 0]) / s, s, (r[..., 1, 2] + r[..., 2, 1]) / s,
                  (r[..., 0, 2] - r[..., 2, 0]) / s], -1),
        np.stack([(r[..., 0, 2] + r[..., 2, 0]) / s, (r[..., 1, 2] + r[..., 2, 1]) / s, s,
                  (r[..., 1, 0] - r[..., 0, 1]) / s], -1),
        np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s, (r[..., 0, 2] - r[..., 2, 0]) / s,
                  (r[..., 1, 0] - r[..., 0, 1]) / s, s], -1),
    ]
    for i in range(4):
        q = np.where((k == i)[..., None], qs[i] * 0.5, q)
    return pose(M[..., :3, 3], q)


def so3_exp(omega) -> np.ndarray:
    """Unit quaternion (..., 4) of the rotation vector omega (..., 3), rad."""
    omega = _as(omega)
    theta = np.linalg.norm(omega, axis=-1, keepdims=True)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    # sin(theta/2)/theta ~ 1/2 - theta^2/48 near zero.
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(0.5 * safe) / safe)
    return np.concatenate([k * omega, np.cos(0.5 * theta)], axis=-1)


def so3_log(q) -> np.ndarray:
    """Rotation vector (..., 3), rad, angle in [0, pi], of unit quaternions (..., 4)."""
    q = _as(q)
    q = np.where(q[..., 3:4] < 0.0, -q, q)  # q and -q are one rotation; take the short way
    v, w = q[..., :3], np.clip(q[..., 3:4], -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    theta = 2.0 * np.arctan2(s, w)  # well conditioned near 0 and near pi, unlike arccos(w)
    small = s < _SMALL_ANGLE
    safe = np.where(small, 1.0, s)
    w_small = np.where(small, w, 1.0)  # w is 0 at a half turn, where the series is not taken
    # theta/s ~ (2/w)(1 - s^2/(3 w^2)) near identity, where w ~ 1.
    k = np.where(small, 2.0 / w_small * (1.0 - s**2 / (3.0 * w_small**2)), theta / safe)
    return k * v


def _so3_left_jacobian(omega) -> np.ndarray:
    omega = _as(omega)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = np.zeros(omega.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -omega[..., 2], omega[..., 1]
    K[..., 1, 0], K[..., 1, 2] = omega[..., 2], -omega[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -omega[..., 1], omega[..., 0]
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + a * K + b * (K @ K)


def se3_exp(xi) -> np.ndarray:
    """Pose (..., 7) of the twist xi = (rho, omega) (..., 6)."""
    xi = _as(xi)
    rho, omega = xi[..., :3], xi[..., 3:]
    t = np.einsum("...ij,...j->...i", _so3_left_jacobian(omega), rho)
    return np.concatenate([t, so3_exp(omega)], axis=-1)


def se3_log(T) -> np.ndarray:
    """Twist (rho, omega) (..., 6) with se3_exp(se3_log(T)) == T."""
    T = _as(T)
    omega = so3_log(T[..., 3:])
    rho = np.linalg.solve(_so3_left_jacobian(omega), T[..., :3, None])[..., 0]
    return np.concatenate([rho, omega], axis=-1)


def quat_from_rpy(rpy) -> np.ndarray:
    """Quaternion xyzw of roll, pitch, yaw (..., 3), rad, with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    rpy = _as(rpy)
    half = 0.5 * rpy
    cr, cp, cy = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sr, sp, sy = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def rpy_from_quat(q) -> np.ndarray:
    """Roll, pitch, yaw (..., 3), rad, inverse of quat_from_rpy (pitch in [-pi/2, pi/2]).

    Yaw first, then pitch and roll from Rz(-yaw) R = Ry(pitch) Rx(roll): near pitch = +-pi/2 yaw
    is ill-conditioned, and whatever error it has, roll absorbs (Rz(a) Ry(pi/2) = Ry(pi/2)
    Rx(-a)), so the angles give the rotation back to rounding even at the singularity."""
    q = _as(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    r10, r11, r12 = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r20 = 2 * (x * z - y * w)
    yaw = np.arctan2(r10, r00)
    c, s = np.cos(yaw), np.sin(yaw)
    pitch = np.arctan2(-r20, c * r00 + s * r10)
    roll = np.arctan2(-(c * r12 - s * r02), c * r11 - s * r01)
    return np.stack([roll, pitch, yaw], axis=-1)


def pose_from_xyz_rpy(xyz_rpy) -> np.ndarray:
    """Pose (..., 7) from (x, y, z, roll, pitch, yaw) (..., 6): metres and rad."""
    v = _as(xyz_rpy)
    return np.concatenate([v[..., :3], quat_from_rpy(v[..., 3:6])], axis=-1)


def xyz_rpy_from_pose(T) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) (..., 6) of poses (..., 7)."""
    T = _as(T)
    return np.concatenate([T[..., :3], rpy_from_quat(T[..., 3:])], axis=-1)


def relative_6vec(T_ref, T) -> np.ndarray:
    """The paper's 6-vector of T relative to T_ref: (x, y, z, roll, pitch, yaw) of T_ref^-1 * T.

    Small for poses near T_ref, whatever T_ref's absolute angles are (no Euler wrap-around)."""
    return xyz_rpy_from_pose(compose(inverse(T_ref), T))


def geodesic_angle(q_a, q_b) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) between quaternions (..., 4)."""
    # 2*atan2(|vec|, |w|) of q_a^-1 q_b stays accurate for tiny angles, unlike 2*acos(|q_a . q_b|).
    rel = quat_multiply(quat_conjugate(q_a), q_b)
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., :3], axis=-1), np.abs(rel[..., 3]))


def weighted_mean(poses, weights=None) -> np.ndarray:
    """Weighted mean pose of a set (M, 7): arithmetic mean of the translations and the
    quaternion average of Markley et al. (principal eigenvector of sum w q q^T), which is
    sign-invariant and does not average Euler angles."""
    poses = _as(poses)
    m = poses.shape[0]
    w = np.full(m, 1.0 / m) if weights is None else _as(weights) / np.sum(weights)
    t = w @ poses[:, :3]
    q = poses[:, 3:]
    A = np.einsum("m,mi,mj->ij", w, q, q)
    _, vecs = np.linalg.eigh(A)
    q_mean = vecs[:, -1]
    if q_mean[3] < 0:
        q_mean = -q_mean
    return pose(t, q_mean)


def tangent_covariance(poses, weights=None, mean=None) -> np.ndarray:
    """Weighted covariance (6, 6) of the 6-vectors of poses relative to their mean (m, rad)."""
    poses = _as(poses)
    m = poses.shape[0]
    w = np.full(m, 1.0 / m) if weights is None else _as(weights) / np.sum(weights)
    mean = weighted_mean(poses, w) if mean is None else _as(mean)
    v = relative_6vec(mean, poses)
    v = v - w @ v
    return (v * w[:, None]).T @ v


def tangent_variance(poses, weights=None, mean=None) -> np.ndarray:
    """Dimension-wise weighted variance (6,) of the 6-vectors of poses relative to their mean:
    (m^2 for x, y, z; rad^2 for roll, pitch, yaw)."""
    return np.diag(tangent_covariance(poses, weights, mean)).copy()
