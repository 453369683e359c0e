"""Section V-B: contact candidates on convex segments of the environment (CoACD), the choice of
the next reference contact by normal sparsity, and the feasibility check that turns a candidate
into a sliding action the robot can execute (IK reachable, approach and slide not blocked under
the current estimate)."""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
from dataclasses import dataclass
from typing import Callable

import numpy as np
import trimesh

from . import se3
from .config import ActionConfig, SdfConfig
from .environment import Environment, cache_dir, from_cache, save_cache
from .types import TRANSIT_BACKOFF, Outcome, OutcomeKind, SlideCommand

__all__ = ["ActionSelector", "Candidates", "check_places", "interior_candidates", "make_candidates", "plan_slide"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Candidates:
    """D contact candidates on the object surface, world frame.

    r: (D, 3) float64 m, n: (D, 3) float64 unit outward normals, segment: (D,) int segment label,
    segment_centroid: (S, 3) float64 m, centre of each segment's candidates."""

    r: np.ndarray
    n: np.ndarray
    segment: np.ndarray
    segment_centroid: np.ndarray

    @property
    def segments(self) -> int:
        return len(self.segment_centroid)


def _segment(env: Environment, config: ActionConfig) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(env.mesh.vertices, env.mesh.faces), threshold=config.coacd_threshold,
                            max_convex_hull=config.coacd_max_parts, seed=0)
    return [trimesh.Trimesh(v, f) for v, f in parts]


# Hull samples farther than this from the mesh are dropped before the exact closest points: only
# those within 1 mm are kept, and trimesh's query slows down badly for far ones (a hull that
# bulges from the mesh: CoACD's parts vary from run to run)
_POOL_REACH = 0.01  # m


def _closest_within(mesh: trimesh.Trimesh, points: np.ndarray, reach: float):
    """trimesh's (closest (P, 3), distance (P,), face (P,)) for the points within `reach` (m) of the
    mesh (warp's BVH decides, float32); the others get distance inf, closest 0 and face 0."""
    import warp as wp

    from . import kernels

    wmesh = kernels.make_mesh(mesh.vertices, mesh.faces, "cpu")
    pts = wp.array(points.astype(np.float32), dtype=wp.vec3, device="cpu")
    d = wp.zeros(len(points), dtype=wp.float32, device="cpu")
    wp.launch(kernels.points_signed_distance, dim=len(points), inputs=[wmesh.id, wp.transform_identity(), pts,
                                                                       2.0 * reach, d], device="cpu")
    near = np.abs(d.numpy()) < reach
    closest, dist, face = np.zeros_like(points), np.full(len(points), np.inf), np.zeros(len(points), dtype=np.int64)
    if np.any(near):
        closest[near], dist[near], face[near] = trimesh.proximity.closest_point(mesh, points[near])
    return closest, dist, face


# m of the same face all around a validation touch's place, widest first: the first that leaves
# CHECK_PLACES places. A wine rack's slats have one place of 1000 at 2.5 cm, and without a check
# its runs stopped by the paper's five consecutive iterations (benchmarks/ACCURACY.md)
CHECK_MARGINS = (0.025, 0.015, 0.01)
CHECK_PLACES = 20


def check_places(env: Environment, candidates: Candidates) -> np.ndarray:
    """(D,) bool: where a validation touch may go, `interior_candidates` at the widest of
    CHECK_MARGINS that leaves at least CHECK_PLACES of them (the narrowest's, where none does)."""
    for margin in CHECK_MARGINS:
        inside = interior_candidates(env, candidates, margin)
        if inside.sum() >= CHECK_PLACES:
            break
    return inside


def interior_candidates(env: Environment, candidates: Candidates, margin: float) -> np.ndarray:
    """(D,) bool: the candidates whose face goes on for `margin` (m) all around, four points that
    far along the tangent plane lying on the mesh within 1 mm. A check touched there keeps its
    prediction when the estimate is a millimetre off; one at an edge may then miss."""
    n = candidates.n
    t1 = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    pts = np.concatenate([candidates.r + s * margin * t for t in (t1, t2) for s in (1.0, -1.0)])
    _, dist, _ = _closest_within(env.mesh, pts, 0.002)
    return np.all(dist.reshape(4, -1) < 1e-3, axis=0)


def make_candidates(env: Environment, config: ActionConfig, sdf_config: SdfConfig, seed: int = 0) -> Candidates:
    """Sample D candidates on the parts of the surface that each convex segment covers; cached
    with the SDF (keyed by mesh content and the segmentation parameters)."""
    key = hashlib.sha256(
        f"cand3|{env.content_hash()}|{config.candidates}|{config.coacd_threshold}|{config.coacd_max_parts}|"
        f"{config.floor_height}|{seed}".encode()
    ).hexdigest()[:20]
    path = os.path.join(cache_dir(sdf_config), f"candidates-{key}.npz")

    def load() -> Candidates:
        with np.load(path) as z:
            return Candidates(z["r"], z["n"], z["segment"], z["segment_centroid"])

    return from_cache(path, load, lambda: _sample_candidates(env, config, seed, path))


def _sample_candidates(env: Environment, config: ActionConfig, seed: int, path: str) -> Candidates:
    parts = _segment(env, config)
    rng = np.random.default_rng(seed)
    pool_r, pool_label = [], []
    for k, part in enumerate(parts):
        pts, _ = trimesh.sample.sample_surface(part, 40 * config.candidates // max(1, len(parts)) + 200, seed=rng)
        pool_r.append(pts)
        pool_label.append(np.full(len(pts), k))
    pool_r, pool_label = np.concatenate(pool_r), np.concatenate(pool_label)
    closest, dist, face = _closest_within(env.mesh, pool_r, _POOL_REACH)
    # Keep the hull samples that lie on the real surface (not on faces where parts meet) and are
    # not on the floor the object stands on.
    normals = env.mesh.face_normals[face]
    keep = (dist < 1e-3) & (closest[:, 2] > config.floor_height + 0.005)
    keep &= ~((normals[:, 2] < -0.7) & (closest[:, 2] < config.floor_height + 0.02))
    if not np.any(keep):
        raise ValueError(f"no contact candidates found on {env.name}: is the mesh above actions.floor_height?")
    # Area sampling would leave a thin face (a table top's 4 cm edge: 3% of its segment's area)
    # almost without candidates although it is what constrains the direction along its normal:
    # each planar facet gets candidates in proportion to sqrt(its area), its weight shared by
    # its pool samples. A curved surface (facets of one triangle) stays uniform.
    facet_of = np.arange(len(env.mesh.faces))
    facet_area = env.mesh.area_faces.copy()
    for k, (facet, area) in enumerate(zip(env.mesh.facets, env.mesh.facets_area)):
        facet_of[facet], facet_area[facet] = len(facet_of) + k, area
    pool = np.nonzero(keep)[0]
    _, which, count = np.unique(facet_of[face[pool]], return_inverse=True, return_counts=True)
    w = np.sqrt(facet_area[face[pool]]) / count[which]
    idx = rng.choice(pool, size=min(config.candidates, len(pool)), replace=False, p=w / w.sum())
    r, n, lab = closest[idx], normals[idx], pool_label[idx]
    used, lab = np.unique(lab, return_inverse=True)
    centroid = np.stack([r[lab == s].mean(axis=0) for s in range(len(used))])
    save_cache(path, r=r, n=n, segment=lab, segment_centroid=centroid)
    log.info("%d contact candidates on %d convex segments of %s", len(r), len(used), env.name)
    return Candidates(r, n, lab, centroid)


# The hand travels via a point TRANSIT_BACKOFF behind the start (types.py); or, where the straight way there is blocked (into a shelf's compartment from above, under a
# table top), first to a point this far in front of that one, towards the base
TRANSIT_RETREAT = (0.2, 0.35)
# rad the hand may lean away from the base when it cannot face a surface squarely
HAND_TILT = 0.7


def hand_quat(approach_axis_ee: np.ndarray, n: np.ndarray, slide: np.ndarray, yaw: float) -> np.ndarray:
    """Orientation whose approach axis points along -n, with the hand's x axis along the slide
    direction turned by `yaw` about n."""
    z = -n / np.linalg.norm(n)
    x = slide - (slide @ z) * z
    x /= np.linalg.norm(x)
    x = np.cos(yaw) * x + np.sin(yaw) * np.cross(z, x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    q_world_target = se3.from_matrix(M)[3:]
    # map the configured approach axis onto the hand's z
    a = np.asarray(approach_axis_ee, dtype=np.float64)
    a /= np.linalg.norm(a)
    axis = np.array([a[1], -a[0], 0.0])  # a x z
    if np.linalg.norm(axis) < 1e-9:
        q_align = np.array([0, 0, 0, 1.0]) if a[2] > 0 else np.array([1.0, 0, 0, 0])
    else:
        q_align = se3.so3_exp(axis / np.linalg.norm(axis) * np.arccos(np.clip(a[2], -1, 1)))
    return se3.quat_multiply(q_world_target, q_align)


def ee_pose_for_tip(p_tip_base: np.ndarray, quat_base_ee: np.ndarray, tip_ee: np.ndarray) -> np.ndarray:
    """T_base_ee (..., 7) putting the hand's tip at p_tip_base (..., 3) with orientation
    quat_base_ee (4,)."""
    p = np.asarray(p_tip_base, dtype=np.float64)
    return np.concatenate([p - se3.quat_rotate(quat_base_ee, tip_ee),
                           np.broadcast_to(np.asarray(quat_base_ee, dtype=np.float64), p.shape[:-1] + (4,))], axis=-1)


def transit_waypoints(T_base_home: np.ndarray, T_base_start: np.ndarray, n_base: np.ndarray,
                      via_base: np.ndarray | None = None) -> list[np.ndarray]:
    """Hand poses (base frame) the arm passes on its way from home to an action's start."""
    if via_base is None:
        via_base = transit_routes(T_base_start, n_base)[0]
    return [T_base_home, *np.asarray(via_base, dtype=np.float64).reshape(-1, 7), T_base_start]


def transit_routes(T_base_start: np.ndarray, n_base: np.ndarray) -> list[np.ndarray]:
    """The via points (K, 7) the planner tries, in order: straight to the point behind the start;
    or first to a point in front of it, pulled back horizontally towards the base, so that the
    hand enters a compartment or the space under a table top from the front."""
    pre = np.concatenate([T_base_start[:3] + TRANSIT_BACKOFF * np.asarray(n_base), T_base_start[3:]])
    routes = [pre[None]]
    back = -pre[:3] * np.array([1.0, 1.0, 0.0])
    if np.linalg.norm(back) > 1e-6:
        back /= np.linalg.norm(back)
        routes += [np.stack([np.concatenate([pre[:3] + k * back, pre[3:]]), pre]) for k in TRANSIT_RETREAT]
    return routes


def joint_path(ik: Callable, poses: list[np.ndarray], q0: np.ndarray) -> np.ndarray | None:
    """Joint angles along straight lines through base-frame hand poses, every 2 cm: each IK solve
    (ik(T, q_seed), no random restarts: deterministic) seeded by the previous one, so that the arm
    follows the line without flipping. None where it cannot."""
    path = [np.asarray(q0, dtype=np.float64)]
    for a, b in zip(poses[:-1], poses[1:]):
        for T in interpolate_poses(a, b, 0.02, 0.2)[1:]:
            q = ik(T, path[-1])
            if q is None or np.max(np.abs(q - path[-1])) > 0.5:
                return None
            path.append(q)
    return np.stack(path)


def approach_posture(ik: Callable, T_start: np.ndarray, T_contact: np.ndarray,
                     q_start: np.ndarray) -> np.ndarray | None:
    """The contact posture the approach from q_start (at hand pose T_start) reaches by following
    its line (joint_path), or None. A solve of the contact pose alone may land on another branch:
    the impedance's posture target then swings the arm across at over 1 rad/s during the
    approach, which joint torques read as a touch (MuJoCo table: 11 cm before the top)."""
    path = joint_path(ik, [T_start, T_contact], q_start)
    return None if path is None else path[-1]


def transit_joint_path(robot, waypoints: list[np.ndarray], q_start: np.ndarray | None) -> np.ndarray | None:
    """The joint path from home (robot.q_neutral) through the waypoints to the start, as the
    driver moves and the planner checks it: along the Cartesian waypoints where the arm can
    follow them continuously, else in joint space between IK solutions of the waypoints (near
    joint limits a straight Cartesian line may not exist; `joint_space_way`). None if the start
    is unreachable. Resampled to steps of at most 0.02 rad."""
    ik = lambda T, seed: robot.ik(T, seed, restarts=0)  # noqa: E731
    path = joint_path(ik, waypoints, robot.q_neutral)
    if path is None:
        path = joint_space_way(robot, waypoints, q_start)
        if path is None:
            return None
    return resample_joints(path)


POSTURE_SEEDS = 16  # IK seeds a joint-space transit tries for its start's posture, beside the planner's


def joint_space_way(robot, waypoints: list[np.ndarray], q_hint: np.ndarray | None) -> np.ndarray | None:
    """(K, nq) home, the via points' IK solutions (solved backwards from the start's, until one
    fails) and the start's posture: the way of least travel of the arm's fastest point
    (`joint_travel`, straight in joint space between them) among the postures at the start from
    q_hint (the planner's solve), from home turned towards the start and from POSTURE_SEEDS fixed
    seeds across the joint range; None if none reaches the start. A 7-joint arm reaches a start
    beside its base in postures whose ways from home differ by a metre (Panda, table: 2.2 against
    1.5 m), and that way is slow under a wide estimate. Deterministic: the driver finds the
    planner's way again."""
    ik = lambda T, seed: robot.ik(T, seed, restarts=0)  # noqa: E731
    home, T_start = robot.q_neutral, waypoints[-1]
    seeds = [home.copy()]
    seeds[0][0] = np.clip(np.arctan2(T_start[1], T_start[0]), robot.q_lower[0], robot.q_upper[0])
    seeds += list(np.random.default_rng(0).uniform(robot.q_lower, robot.q_upper, (POSTURE_SEEDS, robot.nq)))
    postures = [] if q_hint is None else [np.asarray(q_hint, dtype=np.float64)]
    postures += [q for q in (ik(T_start, seed) for seed in seeds) if q is not None]
    best, best_travel = None, np.inf
    steps = np.linspace(0.0, 1.0, 9)[1:, None]
    for q_start in postures:
        qs = [home]
        for T in waypoints[-2:0:-1]:  # the via points, solved backwards from the start
            q = ik(T, q_start if len(qs) == 1 else qs[1])
            if q is None:
                break
            qs.insert(1, q)
        way = np.stack(qs + [q_start])
        coarse = np.concatenate([way[:1]] + [a + steps * (b - a) for a, b in zip(way[:-1], way[1:])])
        travel = joint_travel(robot, coarse).sum()
        if travel < best_travel:
            best, best_travel = way, travel
    return best


def resample_joints(path: np.ndarray, step: float = 0.02) -> np.ndarray:
    """The joint path (K, nq) with points added so that no joint moves more than `step` (rad)
    between two."""
    steps = np.maximum(1, np.ceil(np.max(np.abs(np.diff(path, axis=0)), axis=1) / step)).astype(int)
    return np.concatenate([path[:1]] + [a + (b - a) * (np.arange(1, k + 1) / k)[:, None]
                                        for a, b, k in zip(path[:-1], path[1:], steps)])


def command_start(cmd: SlideCommand, tip_ee: np.ndarray) -> np.ndarray:
    """T_base_ee (7,) where the command's approach starts."""
    lead = tip_ee if cmd.lead_ee is None else cmd.lead_ee
    return ee_pose_for_tip(np.asarray(cmd.r_base) + cmd.standoff * np.asarray(cmd.n_base), cmd.quat_base_ee, lead)


def command_route(robot, cmd: SlideCommand) -> np.ndarray | None:
    """The joint path (K, nq) of the command's transit from home, as the driver moves it and the
    way back home reverses it; None if its start is unreachable."""
    T_start = command_start(cmd, robot.tip_ee)
    return transit_joint_path(robot, transit_waypoints(robot.T_base_home, T_start, cmd.n_base, cmd.via_base),
                              cmd.q_start)


def hop_via(T_base_from: np.ndarray, n_from: np.ndarray, T_base_to: np.ndarray, n_to: np.ndarray) -> np.ndarray:
    """(2, 7) the via poses of the way from one action's start to the next one's: TRANSIT_BACKOFF
    back along the first's normal, across to TRANSIT_BACKOFF in front of the second."""
    return np.stack([np.concatenate([T[:3] + TRANSIT_BACKOFF * np.asarray(n), T[3:]])
                     for T, n in ((T_base_from, n_from), (T_base_to, n_to))])


def hop_joint_path(robot, q_from: np.ndarray, via_base: np.ndarray, T_base_to: np.ndarray,
                   q_to: np.ndarray) -> np.ndarray | None:
    """The joint path (K, nq) of a hop, as the driver moves it: from the arm at q_from straight
    back to via_base[0] (`joint_path`), across in joint space, and straight from via_base[1] to
    T_base_to, ending at q_to (where the arm would come from home: the way home starts there;
    that last line is solved backwards from it). Across in joint space, because the two hands
    may be turned far apart about the normal, and a straight Cartesian turn takes the wrist to its
    limit. None where the arm cannot follow the lines."""
    ik = lambda T, seed: robot.ik(T, seed, restarts=0)  # noqa: E731
    via = np.asarray(via_base, dtype=np.float64).reshape(-1, 7)
    up = joint_path(ik, [robot.fk(q_from), via[0]], q_from)
    down = joint_path(ik, [T_base_to, via[-1]], q_to)
    if up is None or down is None:
        return None
    return resample_joints(np.concatenate([up, down[::-1]]))


def joint_travel(robot, path: np.ndarray) -> np.ndarray:
    """(K - 1,) m each step of a joint path counts as when the driver times it: the farthest any
    point of the arm or the hand moves (`RobotModel.body_points_base`), or the joints' travel at
    0.2 m of lever where nothing moves far (a wrist turning in place). The impact of a link is
    what its own speed gives: along the UR5's transits the arm's fastest point moved up to 1.6x
    as fast as the finger tips."""
    pts = np.stack([robot.body_points_base(q) for q in path])  # (K, P, 3)
    return np.maximum(np.linalg.norm(np.diff(pts, axis=0), axis=2).max(axis=1),
                      np.max(np.abs(np.diff(path, axis=0)), axis=1) * 0.2)


CORNER_COS = 0.5  # a joint path turning by more than 60 degrees comes to rest there
RAMP_TIME = 0.5  # s a joint move from rest takes to reach its speed, and to stop from it


def path_corners(path: np.ndarray) -> list[int]:
    """Indices of the inner points of a joint path (K, nq) where its direction turns by more than
    acos(CORNER_COS) (repeated points skipped)."""
    d = np.diff(np.asarray(path, dtype=np.float64), axis=0)
    moving = np.nonzero(np.linalg.norm(d, axis=1) > 1e-9)[0]
    u = d[moving] / np.linalg.norm(d[moving], axis=1)[:, None]
    turns = np.nonzero(np.sum(u[:-1] * u[1:], axis=1) < CORNER_COS)[0]
    return [int(moving[k + 1]) for k in turns]


def slow_stretch(poses: np.ndarray, least: np.ndarray, slow_clearance: float) -> float:
    """The hand travel (m) of a way through `poses` (K, 7) from where its least clearance (K,)
    first comes under slow_clearance to its end, at least TRANSIT_SETTLE."""
    near = np.nonzero(least < slow_clearance)[0]
    if not len(near):
        return TRANSIT_SETTLE
    return max(TRANSIT_SETTLE, float(np.linalg.norm(np.diff(poses[near[0]:, :3], axis=0), axis=1).sum()))


def slow_split(robot, path: np.ndarray, slow_distance: float) -> int:
    """The index of a joint path (K, nq) where its slow part begins: the last `slow_distance` m
    of the hand's travel (its frame's origin), at least one step."""
    p = np.stack([robot.fk_rotation_translation(q)[1] for q in path])
    to_go = np.concatenate([np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1)[::-1])[::-1], [0.0]])
    return min(int(np.argmax(to_go <= slow_distance)), len(path) - 2)


def travel_time(robot, path: np.ndarray, slow: float, fast_speed: float, slow_speed: float,
                lead: float = 0.0) -> float:
    """s a joint path (K, nq) takes as the driver moves it: at fast_speed, then at slow_speed from
    `slow_split`, and its first `lead` m of hand travel at slow_speed too (a way out of a start,
    next to the object), each stretch timed by its fastest point (`joint_travel`), a RAMP_TIME
    more for each move from rest to rest (`path_corners`)."""
    steps = joint_travel(robot, path)
    k = slow_split(robot, path, slow)
    j = k - slow_split(robot, path[:k + 1][::-1], lead) if lead > 0 and k > 0 else 0
    legs = [path[:j + 1], path[j:k + 1], path[k:]]
    ramps = sum(len(path_corners(leg)) + 1 for leg in legs if len(leg) >= 2) * RAMP_TIME
    return float((steps[:j].sum() + steps[k:].sum()) / slow_speed + steps[j:k].sum() / fast_speed + ramps)


def interpolate_poses(T_a: np.ndarray, T_b: np.ndarray, step: float, lever: float) -> np.ndarray:
    """Poses from T_a to T_b (straight line, slerp) no more than `step` apart for any point
    within `lever` of the frame origin. (K, 7)."""
    q_a, q_b = T_a[3:], (T_b[3:] if T_a[3:] @ T_b[3:] >= 0 else -T_b[3:])
    w = se3.so3_log(se3.quat_multiply(se3.quat_conjugate(q_a), q_b))
    length = float(np.linalg.norm(T_b[:3] - T_a[:3])) + float(np.linalg.norm(w)) * lever
    s = np.linspace(0.0, 1.0, max(2, int(np.ceil(length / step)) + 1))[:, None]
    return np.concatenate([(1 - s) * T_a[:3] + s * T_b[:3], se3.quat_multiply(q_a, se3.so3_exp(w * s))], axis=1)


# The arm moves at full speed only where it stays actions.slow_clearance from the object under
# every pose this many standard deviations from the estimate (benchmarks/DECISIONS.md: at two, a
# first action crossed a shelf at full speed)
SPREAD_SIGMAS = 3.0
MIN_STANDOFF = 0.03  # m: the approach starts no nearer than this (the nearest point its check samples)
TRANSIT_SETTLE = 0.02  # m: the least of a transit's end that goes slowly, into the start


def spread_poses(T_world_base: np.ndarray, covariance: np.ndarray, sigmas: float = SPREAD_SIGMAS) -> np.ndarray:
    """(13, 7): the estimate T_world_base, then the poses `sigmas` standard deviations from it
    along each principal axis of covariance (6, 6) (the 6-vector x, y, z, roll, pitch, yaw of
    mean^-1 X, m and rad), the six + then the six -. What `least_clearance` reads."""
    cov = np.asarray(covariance, dtype=np.float64)
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    S = V * (sigmas * np.sqrt(np.clip(w, 0.0, None)))  # its columns: the axes, scaled
    T = np.asarray(T_world_base, dtype=np.float64)
    return np.concatenate([T[None], se3.compose(T, se3.pose_from_xyz_rpy(np.concatenate([S.T, -S.T])))])


def least_clearance(gaps: np.ndarray) -> np.ndarray:
    """(K,) the least clearance (m) at each of K places from gaps (13, K), the clearances there
    under `spread_poses`. Were the clearance linear in the pose error, its minimum over the
    ellipsoid of those standard deviations would be g0 - sqrt(sum_k ((g+_k - g-_k) / 2)^2),
    whatever square root of the covariance gave the axes; the poses' own minimum adds what the
    linearization misses (an edge, a corner). Directional: a table top touched once is known in
    height while still uncertain across, and the hand above it may go fast."""
    gaps = np.asarray(gaps, dtype=np.float64)
    if len(gaps) == 1:
        return gaps[0]
    half = 0.5 * (gaps[1:7] - gaps[7:13])
    return np.minimum(gaps[0] - np.sqrt(np.sum(half * half, axis=0)), gaps.min(axis=0))


def _in_base_column(T_base_ee: np.ndarray, points_ee: np.ndarray, config: ActionConfig) -> np.ndarray:
    """(K,) bool: whether the hand (points_ee (P, 3) at each of the poses (K, 7)) enters the
    robot's own base and shoulder: a vertical column of actions.base_keepout_radius about the
    base's z axis, up to actions.base_keepout_height above it. Joint torques would read such a
    self-collision as a touch of the object."""
    pts = se3.transform_points(T_base_ee[:, None, :], np.asarray(points_ee, dtype=np.float64).reshape(1, -1, 3))
    inside = (np.hypot(pts[..., 0], pts[..., 1]) < config.base_keepout_radius) & (
        pts[..., 2] < config.base_keepout_height)
    return inside.any(axis=1)


# The hand's way along a face (the approach's last point, the slide, what lies ahead of it) is
# checked HOVER above the face; a hand pose nearer the object than BLOCKED_GAP there is blocked
HOVER = 0.005  # m
BLOCKED_GAP = 0.002  # m


def plan_slide(
    action: int,
    r_world: np.ndarray,
    n_world: np.ndarray,
    slide_world: np.ndarray,
    T_world_base: np.ndarray,
    ik: Callable[[np.ndarray, np.ndarray | None], np.ndarray | None],
    clearance_of: Callable[[np.ndarray], np.ndarray],
    tip_ee: np.ndarray,
    approach_axis_ee: np.ndarray,
    config: ActionConfig,
    T_base_home: np.ndarray | None = None,
    margin: float = 0.0,
    arm_clearance_of: Callable[[np.ndarray], float] | None = None,
    slow_clearance: float = 0.0,
    transit_path_of: Callable[[list[np.ndarray], np.ndarray], tuple[np.ndarray, np.ndarray] | None] | None = None,
    hand_points_ee: np.ndarray | None = None,
    least_clearance_of: Callable[[np.ndarray, np.ndarray | None], np.ndarray] | None = None,
    arm_first_of: Callable[[np.ndarray, np.ndarray, np.ndarray, float], bool] | None = None,
) -> tuple[SlideCommand | None, str]:
    """The candidate as a sliding action under the estimate T_world_base, or (None, reason).

    ik(T_base_ee, q_seed) -> q or None; clearance_of(T_base_ee (K, 7)) -> (K,) distances from
    the hand to the object under the estimate (m). `margin` (m) is added to the clearance of the
    start and the transit: what the estimate's own uncertainty may hide. arm_clearance_of(qs (K,
    nq)) -> (K,) distances (m) from the arm's other links to the object: the start and the
    contact must leave the arm clear (reaching under a table top, the forearm would hit its edge),
    and the slide ends before the arm would come nearer.

    With T_base_home, the transit from home to the start must be clear too, along one of
    `transit_routes`: the hand's poses on the way, or with transit_path_of(waypoints, q_start) ->
    (joint path (K, nq), hand poses (K, 7)) the very path the driver will move along, for the
    hand and (with arm_clearance_of) every link. The transit goes slowly from where the arm first
    comes within `slow_clearance` (m) of the object: an estimate that is off makes its
    collisions there, and a slow one stays gentle. least_clearance_of(T_base_ee (K, 7), q (K, nq)
    or None) -> (K,): how near the hand (and, given q, the arm) may come to the object there
    under the estimate's uncertainty (`least_clearance`); without it, under the estimate. The
    approach starts where it first comes within `slow_clearance` by that measure (at most
    actions.standoff from r): nearer once the estimate is sure of the face, the rest of the way
    in at transit speed. hand_points_ee (P, 3): the hand's shape, for the point a tilted hand
    leads with (without it the hand is not tilted). arm_first_of(q_contact, T_base_ee at r, n,
    standoff) -> whether, under a pose the estimate's uncertainty allows, the arm would meet the
    object before the hand along the approach (the candidate is then not planned)."""
    T_base_world = se3.inverse(T_world_base)
    r = se3.transform_points(T_base_world, r_world)
    n = se3.quat_rotate(T_base_world[3:], n_world)
    d = se3.quat_rotate(T_base_world[3:], slide_world)
    reason = "unreachable"
    # The hand square to the face, at the full standoff and any yaw, else at half of it; else
    # tilted by HAND_TILT away from the base, the wrist coming from the robot's side: between a
    # shelf's boards neither the hand 12 cm above a board nor the wrist stacked on it fit.
    away = r - (r @ n) * n
    tilts = (0.0, HAND_TILT) if np.linalg.norm(away) > 0.05 and hand_points_ee is not None else (0.0,)
    yaws = (0.0, np.pi, 0.5 * np.pi, -0.5 * np.pi)
    hands = {}  # (tilt, yaw) -> (orientation, the point the hand leads with)
    for tilt, yaw in itertools.product(tilts, yaws):
        facing = n - np.tan(tilt) * away / max(np.linalg.norm(away), 1e-9)
        q = hand_quat(approach_axis_ee, facing / np.linalg.norm(facing), d, yaw)
        lead = tip_ee if tilt == 0.0 else hand_points_ee[np.argmax(-se3.quat_rotate(q, hand_points_ee) @ n)]
        hands[tilt, yaw] = q, lead
    tries = list(itertools.product(tilts, (config.standoff, 0.5 * config.standoff), yaws))
    # approach: hand clear of the object along the way down, until its lead is HOVER above r (the
    # lines of all tries in one query: most candidates fail, and each query costs)
    lines = np.stack([ee_pose_for_tip(r + np.array([s, 0.5 * s, 0.03, HOVER])[:, None] * n, *hands[t, y])
                      for t, s, y in tries]).reshape(-1, 7)
    approach_gaps = clearance_of(lines).reshape(len(tries), 4)
    in_base = _in_base_column(lines, tip_ee if hand_points_ee is None else hand_points_ee, config)
    reaches = {}  # (tilt, yaw) -> a posture at the contact, or None: solved once for both standoffs
    tried = set()

    def unfit(q_start, q_contact, T_contact, T_far, standoff) -> str | None:
        if arm_clearance_of is not None and arm_clearance_of(np.stack([q_start, q_contact])).min() < (
                config.clearance + margin):
            return "arm blocked"
        if arm_first_of is not None and arm_first_of(q_contact, T_contact, n, standoff):
            return "the arm may touch first"
        # where the object is not met yet (an estimate centimetres off) the approach goes on to
        # the overshoot's end: the arm must follow it that far inside its joint limits
        if approach_posture(ik, T_contact, T_far, q_contact) is None:
            return "a joint limit before the overshoot's end"
        return None

    for (tilt, standoff, yaw), gaps, base in zip(tries, approach_gaps, in_base.reshape(len(tries), 4).any(axis=1)):
        q, lead = hands[tilt, yaw]
        if gaps[0] < config.clearance + margin or np.any(gaps[1:] < BLOCKED_GAP):
            reason = "approach blocked"
            continue
        if base:
            reason = "the hand would hit the robot's own base"
            continue
        if (tilt, yaw) not in reaches:
            reaches[tilt, yaw] = ik(ee_pose_for_tip(r, q, lead), None)
        if reaches[tilt, yaw] is None:
            continue
        if least_clearance_of is not None:  # (then: only the last part of a line already checked)
            standoff = _approach_start(r, n, q, lead, standoff, least_clearance_of, slow_clearance)
            if (tilt, standoff, yaw) in tried:  # the half standoff came to the same start
                continue
            tried.add((tilt, standoff, yaw))
        start = ee_pose_for_tip(r + standoff * n, q, lead)
        q_start = ik(start, reaches[tilt, yaw])
        if q_start is None:
            continue
        T_contact, T_far = ee_pose_for_tip(r, q, lead), ee_pose_for_tip(r - config.overshoot * n, q, lead)
        q_contact = approach_posture(ik, start, T_contact, q_start)
        if q_contact is None:
            continue
        if (why := unfit(q_start, q_contact, T_contact, T_far, standoff)) is not None:
            reason = why
            continue
        # slide: shorten it before anything the hand would run into (a wall, a board above)
        steps = np.arange(1, int(config.max_slide / 0.01) + 1) * 0.01
        slide_gaps = clearance_of(ee_pose_for_tip(r + steps[:, None] * d + HOVER * n, q, lead))
        blocked = np.nonzero(slide_gaps < BLOCKED_GAP)[0]
        length = config.max_slide if len(blocked) == 0 else steps[blocked[0]] - 0.01
        if length < 0.02:
            reason = "slide blocked"
            continue
        q_end = ik(ee_pose_for_tip(r + length * d, q, lead), q_contact)
        if q_end is None:
            length *= 0.5
            q_end = ik(ee_pose_for_tip(r + length * d, q, lead), q_contact)
            if q_end is None:
                continue
        if arm_clearance_of is not None:
            # and before where the arm's links would meet the object on the way (the UR5's
            # wrist_2_link met the workcell's box mid-slide, under an estimate 3 mm off): the
            # postures along it, between those at its two ends, every centimetre
            along = np.linspace(0.0, 1.0, max(2, int(np.ceil(length / 0.01)) + 1))
            gaps = arm_clearance_of((1 - along[:, None]) * q_contact + along[:, None] * q_end)
            near = np.nonzero(gaps < config.clearance + margin)[0]
            if len(near):
                length = along[near[0]] * length - 0.01
                if length < 0.02:
                    reason = "arm blocked on the slide"
                    continue
        via, slow = None, TRANSIT_BACKOFF
        if T_base_home is not None:
            route = _transit_route(T_base_home, start, n, q_start, clearance_of, config.clearance + margin,
                                   slow_clearance, arm_clearance_of, transit_path_of, least_clearance_of)
            if route is None:
                reason = "transit blocked"
                continue
            via, slow, q_end = route
            if q_end is not None and np.max(np.abs(q_end - q_start)) > 1e-6:
                # the driver approaches from where the transit ends: for a redundant arm (the
                # xArm 7) another posture than q_start
                q_contact = approach_posture(ik, start, T_contact, q_end)
                why = "contact unreachable from the transit's end" if q_contact is None else unfit(
                    q_end, q_contact, T_contact, T_far, standoff)
                if why is not None:
                    reason = why
                    continue
        return SlideCommand(action, r, n, d, q, standoff, config.overshoot, float(length),
                            config.event_spacing, q_start, slow, via, None if tilt == 0.0 else lead), "ok"
    return None, reason


SLIDE_REACH_CAP = 0.3  # m: an estimate less sure of where it slides than this slides slowly all the way


def slide_slow_stretch(cmd: SlideCommand, reach: float, clearance_of: Callable[[np.ndarray], np.ndarray],
                       tip_ee: np.ndarray) -> float:
    """The last stretch (m) of cmd's slide that goes slowly (SlideCommand.slow_slide): from where
    something the hand would run into, HOVER above the face under the estimate (clearance_of, as
    in plan_slide), lies ahead within `reach` (m) of it across the face: the estimate may be that
    far off along the face, and the hand would meet that something at slide speed (the UR5's
    gripper landing on the workcell's box and sliding across it: up to 23.1 N true at 2 cm/s,
    11.8 N at 1 cm/s). All of it beyond SLIDE_REACH_CAP, none under 5 mm."""
    length = cmd.max_slide
    if reach < 0.005:
        return 0.0
    if reach > SLIDE_REACH_CAP:
        return length
    r, n, d = (np.asarray(v, dtype=np.float64) for v in (cmd.r_base, cmd.n_base, cmd.slide_base))
    w_axis = np.cross(n, d)
    u = np.arange(0.01, length + reach + 1e-9, 0.01)  # ahead of the touch, along the slide
    w = np.arange(-reach, reach + 1e-9, 0.01)  # across it
    U, W = (a.ravel() for a in np.meshgrid(u, w, indexing="ij"))
    lead = tip_ee if cmd.lead_ee is None else cmd.lead_ee
    gaps = clearance_of(ee_pose_for_tip(r + U[:, None] * d + W[:, None] * w_axis + HOVER * n, cmd.quat_base_ee,
                                        lead))
    hit = (gaps < BLOCKED_GAP) & (np.abs(W) <= reach)
    if not hit.any():
        return 0.0
    # the first slide position within reach of a point the hand would run into
    first = float(np.min(U[hit] - np.sqrt(reach**2 - W[hit] ** 2)))
    return float(np.clip(length - first, 0.0, length))


def _approach_start(r, n, q, lead, standoff, least_clearance_of, slow_clearance) -> float:
    """The standoff (m) nearest r, in 5 mm steps from `standoff` down to MIN_STANDOFF, above
    which the hand's least clearance along the approach stays at least slow_clearance."""
    if standoff <= MIN_STANDOFF:
        return standoff
    s = np.arange(standoff, MIN_STANDOFF - 1e-9, -0.005)
    least = least_clearance_of(ee_pose_for_tip(r + s[:, None] * n, q, lead), None)
    close = np.nonzero(least < slow_clearance)[0]
    last = (close[0] if len(close) else len(s)) - 1  # the last one before the first too close
    return float(s[max(last, 0)])


def _transit_route(T_base_home, start, n, q_start, clearance_of, clearance, slow_clearance, arm_clearance_of,
                   transit_path_of, least_clearance_of=None) -> tuple[np.ndarray, float, np.ndarray | None] | None:
    """(via points, slow distance, the joint path's last posture or None without transit_path_of)
    of the first of `transit_routes` that keeps the hand (and the arm, given the driver's joint
    path) `clearance` away from the object, or None. The slow part: from where the least
    clearance (`least_clearance_of`, else the clearance under the estimate) first falls under
    `slow_clearance`, and at least TRANSIT_SETTLE."""
    for via in transit_routes(start, n):
        way = transit_waypoints(T_base_home, start, n, via)
        qs = None
        if transit_path_of is None:
            poses = np.concatenate([interpolate_poses(a, b, 0.03, 0.2) for a, b in zip(way[:-1], way[1:])])
        else:
            planned = transit_path_of(way, q_start)
            if planned is None:
                continue
            qs, poses = planned
        gaps = clearance_of(poses)
        if qs is not None and arm_clearance_of is not None:
            gaps = np.minimum(gaps, arm_clearance_of(qs))
        # the arm is at home now, so home is free whatever the estimate says: where a poor estimate
        # puts the object over it, the way out must only not go deeper than that
        if np.any(gaps < min(clearance, gaps[0])):
            continue
        least = gaps if least_clearance_of is None else least_clearance_of(poses, qs)
        return via, slow_stretch(poses, least, slow_clearance), None if qs is None else qs[-1]
    return None


class ActionSelector:
    """Chooses the next reference contact among the candidates (see `select`), remembering the
    normals of previous actions (Eq. rho) and which candidates' actions failed on the robot."""

    def __init__(self, candidates: Candidates, config: ActionConfig, rng: np.random.Generator):
        self.c, self.config, self.rng = candidates, config, rng
        self.previous_normals: list[np.ndarray] = []
        self.tried = 0  # candidates checked for the last selection
        # the failures of each candidate's actions on the robot (see `report`); one with two is
        # checked only after the others. Not what the planner found infeasible: that holds under
        # one estimate only (benchmarks/DECISIONS.md)
        self.failures = np.zeros(len(candidates.r), dtype=np.int32)
        self._slides: np.ndarray | None = None  # (D, 3) slide_direction of every candidate, world frame

    def sparsity(self, idx: np.ndarray) -> np.ndarray:
        if not self.previous_normals:
            return np.full(len(idx), np.pi)
        cos = np.clip(self.c.n[idx] @ np.stack(self.previous_normals).T, -1.0, 1.0)
        return np.arccos(cos).min(axis=1)

    def slide_direction(self, i: int) -> np.ndarray:
        """Towards the segment's centre, within the tangent plane: long slides, ending at an edge
        (from the centre itself, along a fixed tangent)."""
        n = self.c.n[i]
        v = self.c.segment_centroid[self.c.segment[i]] - self.c.r[i]
        v -= (v @ n) * n
        if np.linalg.norm(v) < 0.01:
            v = np.cross(n, np.eye(3)[np.argmin(np.abs(n))])
        return v / np.linalg.norm(v)

    def variance_reduction(self, T_world_base: np.ndarray, covariance: np.ndarray, sigma: float,
                           scale: np.ndarray) -> np.ndarray:
        """(D,) how much each candidate's slide is expected to shrink sum_i Var_i / scale_i^2 of the
        estimate's 6-vector (the variances in units of what convergence asks for), linearized:
        particles X = X_hat (dt, Exp(dw)) with (dt, dw) ~ N(0, covariance) put the robot's point
        r_b at r_b + dt + dw x r_b, so an event there observes n_b . dt + (r_b x n_b) . dw with
        noise sigma (m). The slide's events lie at r_b + s_k v_b (s_k = 0, event_spacing, ...,
        max_slide along its direction v_b): Kalman update of the covariance with those K rows.
        A slide that sweeps a lever across an uncertain rotation beats a touch at one place, and
        what is already known well enough counts for little."""
        J = self.slide_rows(T_world_base)
        P = J @ covariance  # (D, K, 6)
        A = P @ J.transpose(0, 2, 1) + sigma**2 * np.eye(J.shape[1])
        # diag(Sigma J^T A^-1 J Sigma): the variance each axis loses
        lost = np.einsum("dki,dki->di", P, np.linalg.solve(A, P))
        return lost @ (1.0 / np.asarray(scale, dtype=float) ** 2)

    def slide_rows(self, T_world_base: np.ndarray) -> np.ndarray:
        """(D, K, 6) what each candidate's K slide events observe of the estimate's 6-vector
        (`variance_reduction`'s linearization: n_b and r_b x n_b at each event's place)."""
        r, n, v = self._base_frame(T_world_base)
        s = np.arange(0.0, self.config.max_slide + 1e-9, self.config.event_spacing)
        rk = r[:, None, :] + s[None, :, None] * v[:, None, :]  # (D, K, 3)
        return np.concatenate([np.broadcast_to(n[:, None, :], rk.shape), np.cross(rk, n[:, None, :])], axis=2)

    def _base_frame(self, T_world_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidates' points, normals and slide directions in the base frame of T_world_base, (D, 3) each."""
        if self._slides is None:
            self._slides = np.stack([self.slide_direction(i) for i in range(len(self.c.r))])
        T_base_world = se3.inverse(T_world_base)
        return (se3.transform_points(T_base_world, self.c.r), se3.quat_rotate(T_base_world[3:], self.c.n),
                se3.quat_rotate(T_base_world[3:], self._slides))

    def select(self, feasible: Callable[[int, np.ndarray], object | None], allowed: np.ndarray | None = None,
               score: np.ndarray | None = None, max_tries: int = 400,
               duration: Callable[[object], float] | None = None):
        """(candidate index, plan) of the next action; `feasible(i, slide_dir)` returns a plan
        or None; `allowed` (D,) bool masks out candidates known to be useless (out of reach);
        `score` (D,) is `variance_reduction`, used by the "uncertainty" strategy.

        "uncertainty": the candidates by score, best first. "sparsity" (the paper): a segment
        uniformly at random, its candidates by normal sparsity, moving to another segment with
        probability switch_prob after each infeasible one. Candidates that failed on the robot
        twice come last. With `duration(plan)` (s of robot time), "uncertainty" checks on past the
        first feasible candidate to the first actions.rate_among of them and takes the one of most
        score per second. Raises RuntimeError if nothing feasible is found."""
        allowed = np.ones(len(self.c.r), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
        score = score if self.config.strategy == "uncertainty" else None
        among = self.config.rate_among if score is not None and duration is not None else 1
        self.tried = 0
        found: list[tuple[int, object]] = []
        for untried in (allowed & (self.failures < 2), allowed & (self.failures >= 2)):
            for i in self._order(untried, score):
                if self.tried >= max_tries or len(found) >= among:
                    break
                self.tried += 1
                plan = feasible(int(i), self.slide_direction(int(i)))
                if plan is not None:
                    found.append((int(i), plan))
            if found:
                break
        if not found:
            raise RuntimeError(f"no feasible contact candidate found after checking {self.tried}")
        i, plan = found[0] if len(found) == 1 else max(found, key=lambda f: score[f[0]] / max(duration(f[1]), 1e-3))
        self.previous_normals.append(self.c.n[i])
        return i, plan

    def _order(self, untried: np.ndarray, score: np.ndarray | None):
        """The candidates of `untried` (D,) bool in the order `select` checks them; the generator
        goes on past one only when it was infeasible."""
        if score is not None:
            idx = np.nonzero(untried)[0]
            # near-ties are broken at random: different places of a face get touched
            yield from idx[np.argsort(-score[idx] * self.rng.uniform(0.8, 1.0, len(idx)))]
            return
        untried = untried.copy()
        while True:
            open_segments = np.array([s for s in range(self.c.segments) if np.any(untried & (self.c.segment == s))])
            if len(open_segments) == 0:
                return
            idx = np.nonzero(untried & (self.c.segment == open_segments[self.rng.integers(len(open_segments))]))[0]
            for i in idx[np.argsort(-(np.round(self.sparsity(idx), 3) + 1e-4 * self.rng.uniform(size=len(idx))))]:
                untried[i] = False
                yield i
                if self.rng.uniform() < self.config.switch_prob:
                    break

    def report(self, candidate: int, outcome: Outcome) -> None:
        """What the driver made of the candidate's action. One that was aborted or refused is not
        chosen again soon (its place looked free under the estimate but was not, or could not be
        reached). A miss counts once for every candidate within 3 cm: under a spread posterior the
        mean estimate keeps predicting that surface where the particles now say it is not, and
        the arm would go back to the same place."""
        if outcome.failed:
            self.failures[candidate] += 2
        elif outcome.kind is OutcomeKind.MISSED:
            self.failures[np.linalg.norm(self.c.r - self.c.r[candidate], axis=1) < 0.03] += 1
