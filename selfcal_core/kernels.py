"""Warp kernels of the particle filter's hot path and of the SDF build.

Stages, one kernel each: `perturb_particles` (motion model), `event_distances` (d^{m,j} of
Eq. hypo_dist, exact over all L points, with the point that attains it), `point_distances` (Phi~
at one given point of the hand per event: the derivatives of d^{m,j} by finite differences of
poses, where only the nearest point moves the minimum), `field_samples` (Phi~ at any points: the
planner's clearance of the arm's links), `anchor_samples` (the SDF at the hand's points under the
anchor pose, for culling), `hand_order_keys` (the order the next stage takes the particles
in), `event_log_likelihood` (the log of one factor of Eq. weight, with culling),
`sum_log_weights` (product over the action's events), then the weighted set's statistics
without leaving the device: `array_max`, `tempering_sums` (ESS of candidate
exponents), `moment_sums` (weights, mean translation, quaternion scatter), `tangent_sums`
(6-vectors about the mean), `sum_chunks` (the chunks' partials summed by groups), `chunk_offsets`,
`weight_cdf` and `systematic_resample`. Each reduction kernel gives one float64 partial per chunk
of particles, and `sum_chunks` one per group of chunks for the host to add, all in a fixed order:
the sums are the same on every run and on every device ordering (no atomic adds; the max, exact
in any order, is the one atomic).

Culling. The grid SDF Phi~ (trilinear over nodes that hold exact truncated distances) obeys
|Phi~(p) - Phi~(c)| <= B(|p - c|) with B(r) = min(sqrt(3) r, r + 2 sqrt(3) Delta): each partial
derivative of a trilinear interpolant is a convex combination of node differences over Delta,
each <= 1, and every interpolated value is within sqrt(3) Delta of the true distance; a node's
quantization error e (sdf.SdfGrid.node_error) grows the first to sqrt(3) (1 + 2 e / Delta) and
the slack to 2 (sqrt(3) Delta + e). So the SDF at the centre of a
cluster of radius r bounds the minimum over the cluster, and a cluster that cannot go below the
running minimum is skipped: branch and bound, the same minimum as the full loop. With the centre
outside the grid (where Phi~ is extended by the distance to the grid) the bound is
min((1 + sqrt(3)) r, 2 r + 2 sqrt(3) Delta). The same bound taken about where an anchor pose (the
last estimate) puts the cluster's centre, with r grown by how far the particle moves the hand from
there (`anchor_offset`), needs no sample of its own: one sample per (event, cluster) serves all
particles, and a converged set skips most clusters without touching the grid. Only a contact
event whose whole-hand lower bound exceeds `far_contact` is not evaluated exactly: it gets the
likelihood of its bound, an upper bound of a weight that is already below e^-32.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import warp as wp

__all__ = [
    "Anchor",
    "anchor_samples",
    "SdfField",
    "array_max",
    "compute_sdf_grid",
    "event_distances",
    "event_log_likelihood",
    "field_samples",
    "hand_order_keys",
    "perturb_particles",
    "point_distances",
    "points_signed_distance",
    "moment_sums",
    "chunk_offsets",
    "sum_chunks",
    "sum_log_weights",
    "systematic_resample",
    "tangent_sums",
    "tempering_sums",
    "weight_cdf",
]

wp.config.quiet = True
# No gradients are ever taken; skipping the adjoint code also avoids warp 1.4's failure to build
# adjoints of structs that hold arrays.
wp.set_module_options({"enable_backward": False})

_SQRT3 = math.sqrt(3.0)


@wp.struct
class SdfField:
    bricks: wp.array3d(dtype=wp.int32)  # per brick of 8^3 nodes: its row in `pool`, or -1 / -2 (all +/- truncation)
    pool: wp.array(dtype=wp.uint8)  # the stored bricks' nodes, 512 per brick: strides above the brick's base
    header: wp.array(dtype=wp.int32)  # per stored brick: base << 16 | stride, in quantization steps
    scale: float  # m per quantization step
    shape: wp.vec3i  # nodes per axis
    origin: wp.vec3  # world position of node (0, 0, 0), m
    resolution: float  # Delta, m
    inv_resolution: float
    lipschitz: float  # sqrt(3) (1 + 2 e / Delta) for the grid with node error e, 1 for the exact mesh distance
    slack: float  # 2 (sqrt(3) Delta + e) for the grid, ~0 for the mesh
    # Phi~ never goes below -truncation (a far inside brick's value): a running minimum down there
    # cannot be beaten but by float rounding (this bound is a few ulps above it); -inf for the mesh
    floor: float
    mesh: wp.uint64  # exact mode: the mesh BVH
    exact: int  # 1: distances from `mesh` instead of the grid


@wp.struct
class CloudArrays:
    points: wp.array(dtype=wp.vec3)  # P^e in the ee frame, m, ordered by cluster
    cluster_start: wp.array(dtype=wp.int32)
    cluster_count: wp.array(dtype=wp.int32)
    cluster_center: wp.array(dtype=wp.vec3)
    cluster_radius: wp.array(dtype=wp.float32)
    center: wp.vec3  # bounding sphere of all points
    radius: float


# Below this offset from the anchor its bounds pick the first cluster and prune; beyond it they are
# too loose, and the particle's own bound at each cluster centre does.
ANCHOR_NEAR = 0.02  # m
SLOPE_STEP = wp.constant(0.01)  # m: the finite differences of the field's slope at the hand's centre
NO_STOP = wp.constant(-1.0e9)  # stop_below of a minimum wanted exactly (a contact's distance)


@wp.struct
class Anchor:
    """One pose near all particles (the last estimate) and Phi~ at every point of the hand under
    it, per event: bounds that prune clusters and points without sampling the SDF."""

    T_world_base: wp.transform
    points: wp.array2d(dtype=wp.vec2)  # (J, L) sdf_sample at T_world_base Gamma_j p_l
    clusters: wp.array2d(dtype=wp.vec2)  # (J, K) min of points' values over cluster c, max of their outside
    enabled: int  # 0: no anchor (the arrays are placeholders)
    near: float  # m: a particle that moves the hand less than this from the anchor uses its bounds (ANCHOR_NEAR)


@wp.struct
class LikelihoodParams:
    inv_two_sigma2: float  # 1 / (2 sigma_P^2)
    log_norm: float  # -log(sqrt(2 pi) sigma_P)
    delta_p: float
    log_epsilon: float
    far_contact: float
    cull: int


@wp.func
def far_value(sdf: SdfField, b: int) -> float:
    """Phi~ at every node of far brick code b (-1: +truncation, -2: -truncation)."""
    q = float(32767.0)
    if b == -2:
        q = -q
    return q * sdf.scale


@wp.func
def brick_value(sdf: SdfField, h: int, n: int) -> float:
    """Node n of the pool, of the brick with header h, in m (integer steps first: exact, as sdf.SdfGrid.nodes)."""
    return float((h >> 16) + int(sdf.pool[n]) * (h & 65535)) * sdf.scale


@wp.func
def sdf_node(sdf: SdfField, i: int, j: int, k: int) -> float:
    """Phi~ at node (i, j, k), as sdf.SdfGrid.nodes."""
    b = sdf.bricks[i >> 3, j >> 3, k >> 3]
    if b < 0:
        return far_value(sdf, b)
    return brick_value(sdf, sdf.header[b], b * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7)))


@wp.func
def sdf_sample(sdf: SdfField, p: wp.vec3) -> wp.vec2:
    """(Phi~(p), distance from p to the grid box); outside the box Phi~ is the value at the
    nearest grid point plus that distance."""
    if sdf.exact != 0:
        q = wp.mesh_query_point_sign_winding_number(sdf.mesh, p, 1.0e6)
        d = float(1.0e6)
        if q.result:
            d = wp.length(p - wp.mesh_eval_position(sdf.mesh, q.face, q.u, q.v)) * q.sign
        return wp.vec2(d, 0.0)
    g = (p - sdf.origin) * sdf.inv_resolution
    nx = sdf.shape[0]
    ny = sdf.shape[1]
    nz = sdf.shape[2]
    cx = wp.clamp(g[0], 0.0, float(nx - 1))
    cy = wp.clamp(g[1], 0.0, float(ny - 1))
    cz = wp.clamp(g[2], 0.0, float(nz - 1))
    outside = wp.length(g - wp.vec3(cx, cy, cz)) * sdf.resolution
    i = wp.min(int(wp.floor(cx)), nx - 2)
    j = wp.min(int(wp.floor(cy)), ny - 2)
    k = wp.min(int(wp.floor(cz)), nz - 2)
    fx = cx - float(i)
    fy = cy - float(j)
    fz = cz - float(k)
    if (i & 7) < 7 and (j & 7) < 7 and (k & 7) < 7:
        # all eight corners in one brick (343 of 512 cells): one brick lookup, and none of the
        # pool when the brick is a far one
        b = sdf.bricks[i >> 3, j >> 3, k >> 3]
        if b < 0:
            return wp.vec2(far_value(sdf, b) + outside, outside)
        # (each node decoded before the lerp, as sdf_node does: the same float32 result either way)
        n = b * 512 + (((i & 7) * 8 + (j & 7)) * 8 + (k & 7))
        h = sdf.header[b]
        c00 = wp.lerp(brick_value(sdf, h, n), brick_value(sdf, h, n + 64), fx)
        c10 = wp.lerp(brick_value(sdf, h, n + 8), brick_value(sdf, h, n + 72), fx)
        c01 = wp.lerp(brick_value(sdf, h, n + 1), brick_value(sdf, h, n + 65), fx)
        c11 = wp.lerp(brick_value(sdf, h, n + 9), brick_value(sdf, h, n + 73), fx)
        return wp.vec2(wp.lerp(wp.lerp(c00, c10, fy), wp.lerp(c01, c11, fy), fz) + outside, outside)
    c00 = wp.lerp(sdf_node(sdf, i, j, k), sdf_node(sdf, i + 1, j, k), fx)
    c10 = wp.lerp(sdf_node(sdf, i, j + 1, k), sdf_node(sdf, i + 1, j + 1, k), fx)
    c01 = wp.lerp(sdf_node(sdf, i, j, k + 1), sdf_node(sdf, i + 1, j, k + 1), fx)
    c11 = wp.lerp(sdf_node(sdf, i, j + 1, k + 1), sdf_node(sdf, i + 1, j + 1, k + 1), fx)
    return wp.vec2(wp.lerp(wp.lerp(c00, c10, fy), wp.lerp(c01, c11, fy), fz) + outside, outside)


@wp.func
def radius_bound(sdf: SdfField, r: float, center_outside: float) -> float:
    """B(r): how far Phi~ can drop from a sphere's centre to any point of the sphere."""
    if center_outside > 0.0:
        return wp.min((sdf.lipschitz + 1.0) * r, 2.0 * r + sdf.slack)
    return wp.min(sdf.lipschitz * r, r + sdf.slack)


@wp.func
def ee_min_distance(sdf: SdfField, T_world_ee: wp.transform, cloud: CloudArrays) -> float:
    """d = min_l Phi~(T_world_ee p_l) over all L points (Eq. hypo_dist)."""
    best = float(1.0e9)
    for i in range(cloud.points.shape[0]):
        best = wp.min(best, sdf_sample(sdf, wp.transform_point(T_world_ee, cloud.points[i]))[0])
    return best


@wp.func
def prune_at(best: float, stop_below: float) -> float:
    """The bound a cluster or point must be below to be visited: the running minimum where the
    minimum itself is wanted; where only whether some point lies below stop_below is (a
    no-contact event), stop_below, which the running minimum is above while the search goes on."""
    if stop_below > NO_STOP:
        return stop_below
    return best


@wp.func
def cluster_min(sdf: SdfField, T_world_ee: wp.transform, cloud: CloudArrays, c: int, best: float,
                stop_below: float, anchor: Anchor, j: int, offset: float, anchored: int) -> float:
    """min(best, Phi~ over cluster c's points), sampling (when anchored) only the points whose
    anchored bound is below `prune_at(best, stop_below)`; returned as soon as it is below
    stop_below."""
    start = cloud.cluster_start[c]
    for i in range(start, start + cloud.cluster_count[c]):
        if anchored == 0 or anchored_bound(sdf, anchor.points[j, i], offset) < prune_at(best, stop_below):
            best = wp.min(best, sdf_sample(sdf, wp.transform_point(T_world_ee, cloud.points[i]))[0])
            if best <= sdf.floor or best < stop_below:  # deep inside (nothing is deeper), or known to be below
                return best
    return best


@wp.func
def cluster_lower_bound(sdf: SdfField, T_world_ee: wp.transform, cloud: CloudArrays, c: int) -> float:
    s = sdf_sample(sdf, wp.transform_point(T_world_ee, cloud.cluster_center[c]))
    return s[0] - radius_bound(sdf, cloud.cluster_radius[c], s[1])


@wp.func
def anchor_offset(T_world_base: wp.transform, anchor: Anchor, T_base_ee: wp.transform, cloud: CloudArrays) -> float:
    """An upper bound of how far any point of the hand lies from where the anchor puts it: the
    hand's centre o moves by |T o - T_a o|, and a point u from it by |(R - R_a) u| <= 2 sin(theta / 2) |u|
    (theta: the angle between the rotations, sin(theta / 2) the vector part of q_a^-1 q)."""
    o = wp.transform_point(T_base_ee, cloud.center)
    shift = wp.length(wp.transform_point(T_world_base, o) - wp.transform_point(anchor.T_world_base, o))
    q = wp.quat_inverse(wp.transform_get_rotation(anchor.T_world_base)) * wp.transform_get_rotation(T_world_base)
    return shift + 2.0 * wp.length(wp.vec3(q[0], q[1], q[2])) * cloud.radius + 1.0e-6


@wp.func
def anchored_bound(sdf: SdfField, s: wp.vec2, offset: float) -> float:
    """Phi~ anywhere within `offset` of where the anchor sampled s = (value, outside): no SDF sample."""
    return s[0] - radius_bound(sdf, offset, s[1])


@wp.func
def ee_min_distance_culled(sdf: SdfField, T_world_base: wp.transform, T_base_ee: wp.transform, cloud: CloudArrays,
                           anchor: Anchor, j: int, stop_below: float, center_value: float) -> float:
    """The same minimum as `ee_min_distance` by branch and bound over the clusters; with
    stop_below (not NO_STOP: a no-contact event, where only whether some point lies below it
    matters) any value below it as soon as one is found, else a value not below it;
    center_value: Phi~ at the hand's centre, which the caller has sampled already. The most
    promising cluster goes first, so that the running minimum prunes the rest (by the anchor's
    bounds, else the one lowest along the field's slope at the hand's centre, else by each
    centre's bound: benchmarks/RESULTS.md). A cluster is
    skipped when its lower bound cannot go below the running minimum: the anchor's (free) where
    the particle is within anchor.near of it, else or then its own centre's (one sample); within
    a cluster so is a point by the anchor's bound."""
    T = T_world_base * T_base_ee
    k = cloud.cluster_start.shape[0]
    anchored = int(0)
    offset = float(0.0)
    if anchor.enabled != 0:
        offset = anchor_offset(T_world_base, anchor, T_base_ee, cloud)
        if offset < anchor.near:  # beyond it the anchor's bounds are too loose to pick the first cluster
            anchored = 1
    first = int(0)
    first_lb = float(1.0e9)
    slope = float(0.0)
    g = wp.vec3(0.0, 0.0, 0.0)
    if anchored == 0:
        # where the field slopes at the hand's centre (not a truncated, flat stretch), the first
        # cluster is the one lowest along its slope, with no sample of its own (the lowest there
        # is on a plane)
        o = wp.transform_point(T, cloud.center)
        g = wp.vec3(sdf_sample(sdf, o + wp.vec3(SLOPE_STEP, 0.0, 0.0))[0] - center_value,
                    sdf_sample(sdf, o + wp.vec3(0.0, SLOPE_STEP, 0.0))[0] - center_value,
                    sdf_sample(sdf, o + wp.vec3(0.0, 0.0, SLOPE_STEP))[0] - center_value)
        slope = wp.length(g)
    for c in range(k):
        lb = float(0.0)
        if anchored != 0:
            lb = anchored_bound(sdf, anchor.clusters[j, c], offset)
        elif slope > 0.5 * SLOPE_STEP:
            lb = wp.dot(g, wp.transform_vector(T, cloud.cluster_center[c] - cloud.center))
            lb = lb - slope * cloud.cluster_radius[c]
        else:
            lb = cluster_lower_bound(sdf, T, cloud, c)
        if lb < first_lb:
            first_lb = lb
            first = c
    best = cluster_min(sdf, T, cloud, first, float(1.0e9), stop_below, anchor, j, offset, anchored)
    if best < stop_below or best <= sdf.floor:
        return best
    for c in range(k):
        if c != first:
            cut = prune_at(best, stop_below)
            if anchored == 0 or anchored_bound(sdf, anchor.clusters[j, c], offset) < cut:
                if cluster_lower_bound(sdf, T, cloud, c) < cut:
                    best = cluster_min(sdf, T, cloud, c, best, stop_below, anchor, j, offset, anchored)
                    if best < stop_below or best <= sdf.floor:
                        return best
    return best


@wp.func
def contact_log_likelihood(d: float, params: LikelihoodParams) -> float:
    return params.log_norm - d * d * params.inv_two_sigma2


@wp.func
def event_ll_from_distance(d: float, contact: int, params: LikelihoodParams) -> float:
    """log of one factor of Eq. weight."""
    if contact != 0:
        return contact_log_likelihood(d, params)
    if d < -params.delta_p:
        return params.log_epsilon
    return 0.0


@wp.kernel
def event_distances(
    particles: wp.array(dtype=wp.transform),  # T_world_base per particle
    T_base_ee: wp.array(dtype=wp.transform),  # Gamma(q_j) per event
    sdf: SdfField,
    cloud: CloudArrays,
    out: wp.array2d(dtype=wp.float32),  # (M, J) d^{m,j}, m
    nearest: wp.array2d(dtype=wp.int32),  # (M, J) the index into cloud.points of the minimum
):
    m, j = wp.tid()
    T = particles[m] * T_base_ee[j]
    best = float(1.0e9)
    arg = int(0)
    for i in range(cloud.points.shape[0]):
        d = sdf_sample(sdf, wp.transform_point(T, cloud.points[i]))[0]
        if d < best:
            best = d
            arg = i
    out[m, j] = best
    nearest[m, j] = arg


@wp.kernel
def field_samples(
    poses: wp.array(dtype=wp.transform),  # T_world_base per pose
    points: wp.array(dtype=wp.vec3),  # (P,) base frame, m
    sdf: SdfField,
    out: wp.array2d(dtype=wp.float32),  # (K, P) Phi~ at poses[k] points[i], m
):
    k, i = wp.tid()
    out[k, i] = sdf_sample(sdf, wp.transform_point(poses[k], points[i]))[0]


@wp.kernel
def point_distances(
    particles: wp.array(dtype=wp.transform),  # T_world_base per pose
    T_base_ee: wp.array(dtype=wp.transform),  # Gamma(q_j) per event
    point: wp.array(dtype=wp.int32),  # (J,) the index into cloud.points to sample for event j
    sdf: SdfField,
    cloud: CloudArrays,
    out: wp.array2d(dtype=wp.float32),  # (K, J) Phi~ there, m
):
    k, j = wp.tid()
    out[k, j] = sdf_sample(sdf, wp.transform_point(particles[k] * T_base_ee[j], cloud.points[point[j]]))[0]


@wp.func
def spread_bits(x: int) -> int:
    """The low 10 bits of x moved to every third bit: one axis of a 30-bit Morton code."""
    v = x & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


@wp.kernel
def hand_order_keys(
    particles: wp.array(dtype=wp.transform),  # T_world_base per particle
    T_base_ee: wp.array(dtype=wp.transform),  # Gamma(q_j) per event: the middle one places the hand
    cloud: CloudArrays,
    origin: wp.vec3,  # world corner of the box the keys cover (the object's), m
    inv_cell: float,  # 1 / the key's cell (box extent / 1024), 1/m
    keys: wp.array(dtype=wp.int32),  # (2M,) Morton code of the hand's centre, in the first M
    order: wp.array(dtype=wp.int32),  # (2M,) m, in the first M: radix_sort_pairs sorts both
):
    m = wp.tid()
    p = wp.transform_point(particles[m] * T_base_ee[T_base_ee.shape[0] // 2], cloud.center)
    u = (p - origin) * inv_cell
    ix = wp.clamp(int(wp.floor(u[0])), 0, 1023)
    iy = wp.clamp(int(wp.floor(u[1])), 0, 1023)
    iz = wp.clamp(int(wp.floor(u[2])), 0, 1023)
    keys[m] = spread_bits(ix) | (spread_bits(iy) << 1) | (spread_bits(iz) << 2)
    order[m] = m


@wp.kernel
def event_log_likelihood(
    particles: wp.array(dtype=wp.transform),
    T_base_ee: wp.array(dtype=wp.transform),
    contact: wp.array(dtype=wp.int32),  # c_j in {0, 1}
    sdf: SdfField,
    cloud: CloudArrays,
    params: LikelihoodParams,
    anchor: Anchor,
    order: wp.array(dtype=wp.int32),  # (>= M,) the particle thread tm weighs: any permutation of 0..M-1
    m_offset: int,  # this launch covers order[m_offset .. m_offset + dim[0]]
    out: wp.array2d(dtype=wp.float32),  # (M, J) log-likelihood of event j for particle m
):
    # launched over (J, M): the threads of a warp take one event for 32 particles, the same branch
    # (contact or not) and, once the particles are close, the same clusters and grid bricks. In
    # `hand_order_keys`'s order the 32 are the particles that put the hand nearest each other,
    # which take the same way through the branch and bound and read the same bricks: at the
    # 15 cm spread the stage takes less than half the time (benchmarks/RESULTS.md)
    j, tm = wp.tid()
    m = order[tm + m_offset]
    T = particles[m] * T_base_ee[j]
    c = contact[j]
    if params.cull == 0:
        out[m, j] = event_ll_from_distance(ee_min_distance(sdf, T, cloud), c, params)
        return
    s = sdf_sample(sdf, wp.transform_point(T, cloud.center))
    lower = s[0] - radius_bound(sdf, cloud.radius, s[1])
    if c != 0:
        if lower > params.far_contact:
            out[m, j] = contact_log_likelihood(lower, params)
        else:
            d = ee_min_distance_culled(sdf, particles[m], T_base_ee[j], cloud, anchor, j, NO_STOP, s[0])
            out[m, j] = contact_log_likelihood(d, params)
        return
    if lower >= -params.delta_p:
        out[m, j] = 0.0  # no point of the hand can be deeper than delta_p
        return
    d = ee_min_distance_culled(sdf, particles[m], T_base_ee[j], cloud, anchor, j, -params.delta_p, s[0])
    out[m, j] = event_ll_from_distance(d, c, params)


@wp.kernel
def anchor_samples(
    anchor_T_world_base: wp.transform,
    T_base_ee: wp.array(dtype=wp.transform),
    sdf: SdfField,
    cloud: CloudArrays,
    points: wp.array2d(dtype=wp.vec2),  # (J, L) Anchor.points
    clusters: wp.array2d(dtype=wp.vec2),  # (J, K) Anchor.clusters
):
    j, c = wp.tid()
    T = anchor_T_world_base * T_base_ee[j]
    start = cloud.cluster_start[c]
    lo = float(1.0e9)
    outside = float(0.0)
    for i in range(start, start + cloud.cluster_count[c]):
        s = sdf_sample(sdf, wp.transform_point(T, cloud.points[i]))
        points[j, i] = s
        lo = wp.min(lo, s[0])
        outside = wp.max(outside, s[1])
    clusters[j, c] = wp.vec2(lo, outside)


@wp.kernel
def sum_log_weights(ll: wp.array2d(dtype=wp.float32), m_offset: int, out: wp.array(dtype=wp.float32)):
    tm = wp.tid()
    m = tm + m_offset
    s = float(0.0)
    for j in range(ll.shape[1]):
        s += ll[m, j]
    out[m] = s


@wp.func
def chunk_range(c: int, chunk: int, n: int) -> wp.vec2i:
    return wp.vec2i(c * chunk, wp.min(n, (c + 1) * chunk))


@wp.func
def tempered_weight(logl: float, lmax: float, lam: wp.float64) -> wp.float64:
    """exp(lambda (log l - max log l)): the unnormalized weight of one stage, in (0, 1]."""
    return wp.exp(lam * (wp.float64(logl) - wp.float64(lmax)))


@wp.kernel
def array_max(x: wp.array(dtype=wp.float32), chunk: int, out: wp.array(dtype=wp.float32)):
    """out[0] = max(out[0], max x), one atomic per chunk: it stays on the device for the kernels
    that shift by it (a max is exact in any order)."""
    r = chunk_range(wp.tid(), chunk, x.shape[0])
    best = float(-3.0e38)
    for i in range(r[0], r[1]):
        best = wp.max(best, x[i])
    wp.atomic_max(out, 0, best)


@wp.kernel
def tempering_sums(
    logl: wp.array(dtype=wp.float32),  # (M,) log-likelihood of the action
    lmax: wp.array(dtype=wp.float32),  # (1,) max log l (array_max)
    lambdas: wp.array(dtype=wp.float64),  # (K,) candidate exponents
    chunk: int,
    out: wp.array2d(dtype=wp.float64),  # (chunks, 2K): sum w (first K), sum w^2 with w = exp(lambda_k (logl - lmax))
):
    c, k = wp.tid()
    r = chunk_range(c, chunk, logl.shape[0])
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    for i in range(r[0], r[1]):
        w = tempered_weight(logl[i], lmax[0], lambdas[k])
        s1 += w
        s2 += w * w
    out[c, k] = s1
    out[c, lambdas.shape[0] + k] = s2


vec6d = wp.types.vector(length=6, dtype=wp.float64)
mat66d = wp.types.matrix(shape=(6, 6), dtype=wp.float64)


@wp.kernel
def moment_sums(
    particles: wp.array(dtype=wp.transform),
    logl: wp.array(dtype=wp.float32),
    lmax: wp.array(dtype=wp.float32),  # (1,) max log l (array_max)
    lam: wp.float64,
    chunk: int,
    out: wp.array2d(dtype=wp.float64),  # (chunks, 21): sum w, sum w^2, sum w t (3, m), sum w q q^T (16)
):
    c = wp.tid()
    r = chunk_range(c, chunk, logl.shape[0])
    sw = wp.vec2d()
    st = wp.vec3d()
    sq = wp.mat44d()
    for i in range(r[0], r[1]):
        w = tempered_weight(logl[i], lmax[0], lam)
        t = wp.transform_get_translation(particles[i])
        q = wp.transform_get_rotation(particles[i])
        qd = wp.vec4d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]), wp.float64(q[3]))
        sw = sw + wp.vec2d(w, w * w)
        st = st + w * wp.vec3d(wp.float64(t[0]), wp.float64(t[1]), wp.float64(t[2]))
        sq = sq + w * wp.outer(qd, qd)
    out[c, 0] = sw[0]
    out[c, 1] = sw[1]
    for a in range(3):
        out[c, 2 + a] = st[a]
    for a in range(4):
        for b in range(4):
            out[c, 5 + 4 * a + b] = sq[a, b]


@wp.func
def rpy_from_quat(q: wp.quat) -> wp.vec3:
    """Roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll), as se3.rpy_from_quat."""
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    roll = wp.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = wp.asin(wp.clamp(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = wp.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return wp.vec3(roll, pitch, yaw)


@wp.kernel
def tangent_sums(
    particles: wp.array(dtype=wp.transform),
    logl: wp.array(dtype=wp.float32),
    lmax: wp.array(dtype=wp.float32),  # (1,) max log l (array_max)
    lam: wp.float64,
    T_mean_inv: wp.transform,  # the inverse of the weighted mean pose
    chunk: int,
    out: wp.array2d(dtype=wp.float64),  # (chunks, 42): sum w v (6), sum w v v^T (36); v = 6-vector of mean^-1 X
):
    c = wp.tid()
    r = chunk_range(c, chunk, logl.shape[0])
    sv = vec6d()
    svv = mat66d()
    for i in range(r[0], r[1]):
        w = tempered_weight(logl[i], lmax[0], lam)
        rel = T_mean_inv * particles[i]
        t = wp.transform_get_translation(rel)
        e = rpy_from_quat(wp.transform_get_rotation(rel))
        v = vec6d(wp.float64(t[0]), wp.float64(t[1]), wp.float64(t[2]),
                  wp.float64(e[0]), wp.float64(e[1]), wp.float64(e[2]))
        sv = sv + w * v
        svv = svv + w * wp.outer(v, v)
    for a in range(6):
        out[c, a] = sv[a]
        for b in range(6):
            out[c, 6 + 6 * a + b] = svv[a, b]


@wp.kernel
def sum_chunks(
    partials: wp.array2d(dtype=wp.float64),  # (chunks, W) one reduction kernel's output
    group: int,
    out: wp.array2d(dtype=wp.float64),  # (groups, W): the sum of each group of `group` chunks, in order
):
    g, w = wp.tid()
    r = chunk_range(g, group, partials.shape[0])
    s = wp.float64(0.0)
    for i in range(r[0], r[1]):
        s += partials[i, w]
    out[g, w] = s


@wp.kernel
def chunk_offsets(
    partials: wp.array2d(dtype=wp.float64),  # (chunks, W) of moment_sums: column 0 the chunk's weight
    groups: wp.array2d(dtype=wp.float64),  # (groups, W) their sum_chunks
    group: int,
    out: wp.array(dtype=wp.float64),  # (chunks,) the sum of the weights of the chunks before
):
    c = wp.tid()
    g = c // group
    s = wp.float64(0.0)
    for i in range(g):
        s += groups[i, 0]
    for i in range(g * group, c):
        s += partials[i, 0]
    out[c] = s


@wp.kernel
def weight_cdf(
    logl: wp.array(dtype=wp.float32),
    lmax: wp.array(dtype=wp.float32),  # (1,) max log l (array_max)
    lam: wp.float64,
    chunk_offset: wp.array(dtype=wp.float64),  # (chunks,) sum of the weights of the chunks before
    chunk: int,
    out: wp.array(dtype=wp.float64),  # (M,) running sum of the unnormalized weights
):
    c = wp.tid()
    r = chunk_range(c, chunk, logl.shape[0])
    s = chunk_offset[c]
    for i in range(r[0], r[1]):
        s += tempered_weight(logl[i], lmax[0], lam)
        out[i] = s


@wp.kernel
def systematic_resample(
    particles: wp.array(dtype=wp.transform),
    cdf: wp.array(dtype=wp.float64),  # (M,) unnormalized, cdf[M-1] = total weight
    offset: wp.float64,  # the one uniform draw in [0, 1)
    out: wp.array(dtype=wp.transform),
):
    """Low-variance resampling: out[i] = the particle whose cdf interval holds (offset + i) / M."""
    i = wp.tid()
    n = cdf.shape[0]
    u = (offset + wp.float64(i)) / wp.float64(n) * cdf[n - 1]
    lo = int(0)
    hi = n - 1
    while lo < hi:  # the first index with cdf > u
        mid = (lo + hi) // 2
        if cdf[mid] > u:
            hi = mid
        else:
            lo = mid + 1
    out[i] = particles[lo]


@wp.func
def quat_from_rotvec(w: wp.vec3) -> wp.quat:
    angle = wp.length(w)
    if angle < 1.0e-9:
        return wp.normalize(wp.quat(0.5 * w[0], 0.5 * w[1], 0.5 * w[2], 1.0))
    return wp.quat_from_axis_angle(w / angle, angle)


@wp.kernel
def perturb_particles(
    particles: wp.array(dtype=wp.transform),
    seed: int,
    sigma_trans: float,  # m
    sigma_rot: float,  # rad
    out: wp.array(dtype=wp.transform),
):
    """Motion model N(X, sigma_t): X * (dt, Exp(dw)) with dt ~ N(0, sigma_trans^2 I) and
    dw ~ N(0, sigma_rot^2 I) in the base frame -- the same tangent the 6-vector uses."""
    m = wp.tid()
    state = wp.rand_init(seed, m)
    dt = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * sigma_trans
    dw = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * sigma_rot
    out[m] = particles[m] * wp.transform(dt, quat_from_rotvec(dw))


@wp.kernel
def points_signed_distance(
    mesh: wp.uint64,
    T_mesh_points: wp.transform,  # maps the points into the mesh's frame
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    out: wp.array(dtype=wp.float32),  # signed distance, m; max_dist where nothing is that close
):
    i = wp.tid()
    p = wp.transform_point(T_mesh_points, points[i])
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
    d = max_dist
    if q.result:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) * q.sign
    out[i] = d


# Coarse sign lattice step, in fine nodes (at most 8). A node with no surface within the truncation
# takes the sign of the nearest coarse node, at most (step/2) sqrt(3) Delta away: the segment between
# them cannot cross the surface while that is below the truncation, so the sign is exact.
_COARSE_MAX = 8


@wp.kernel
def _sdf_coarse_sign(mesh: wp.uint64, origin: wp.vec3, step: float, out: wp.array3d(dtype=wp.float32)):
    i, j, k = wp.tid()
    p = origin + wp.vec3(float(i), float(j), float(k)) * step
    # The winding-number sign is robust inside thin parts, where the normal-based sign is not.
    q = wp.mesh_query_point_sign_winding_number(mesh, p, 1.0e6)
    out[i, j, k] = q.sign


@wp.kernel
def _sdf_nodes(
    mesh: wp.uint64,
    origin: wp.vec3,
    resolution: float,
    truncation: float,
    coarse_sign: wp.array3d(dtype=wp.float32),
    coarse: int,  # the coarse lattice step, in nodes
    i_offset: int,
    out: wp.array3d(dtype=wp.float32),
):
    ti, j, k = wp.tid()
    i = ti + i_offset
    p = origin + wp.vec3(float(i), float(j), float(k)) * resolution
    # Bounded by the truncation, the closest-point search stays cheap far from the surface.
    q = wp.mesh_query_point_sign_winding_number(mesh, p, truncation)
    if q.result:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) * q.sign
        out[i, j, k] = wp.clamp(d, -truncation, truncation)
    else:
        half = coarse // 2
        out[i, j, k] = truncation * coarse_sign[(i + half) // coarse, (j + half) // coarse, (k + half) // coarse]


def make_mesh(vertices: np.ndarray, faces: np.ndarray, device: str) -> wp.Mesh:
    return wp.Mesh(
        points=wp.array(np.asarray(vertices, dtype=np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(np.asarray(faces, dtype=np.int32).ravel(), dtype=wp.int32, device=device),
    )


def compute_sdf_grid(mesh, origin, resolution: float, shape, truncation: float, device: str,
                     threads: int = 0, progress=None) -> np.ndarray:
    """Phi at every node of the grid, (nx, ny, nz) float32, clamped to +-truncation. On the CPU
    the node slabs are split over `threads` threads (0: all cores). progress(planes done, planes),
    when given, is called (from those threads) after each slab; SIGINT stops the build after the
    slabs under way."""
    # the largest step whose nearest coarse node is closer than the truncation
    coarse = min(_COARSE_MAX, math.ceil(2.0 * truncation / (_SQRT3 * resolution)) - 1)
    if coarse < 1:
        raise ValueError(f"sdf.truncation {truncation} must exceed {0.5 * _SQRT3 * resolution:.4f} m "
                         f"(half the diagonal of a cell of the resolution {resolution})")
    wmesh = make_mesh(mesh.vertices, mesh.faces, device)
    o = wp.vec3(*np.asarray(origin, dtype=np.float32))
    cshape = tuple((n - 1 + coarse - 1) // coarse + 1 for n in shape)
    csign = wp.empty(cshape, dtype=wp.float32, device=device)
    wp.launch(_sdf_coarse_sign, dim=cshape, inputs=[wmesh.id, o, float(resolution * coarse), csign], device=device)
    out = wp.empty(tuple(shape), dtype=wp.float32, device=device)
    cancelled, lock, done = threading.Event(), threading.Lock(), [0]
    slab = max(1, SDF_SLAB_NODES // (shape[1] * shape[2]))  # node planes per launch

    def launch(i0: int, i1: int):
        # slab by slab, so that an interrupt stops the build within one slab's time
        for a in range(i0, i1, slab):
            if cancelled.is_set():
                return
            b = min(a + slab, i1)
            wp.launch(_sdf_nodes, dim=(b - a, shape[1], shape[2]),
                      inputs=[wmesh.id, o, float(resolution), float(truncation), csign, coarse, a, out],
                      device=device)
            if progress is not None:
                with lock:
                    done[0] += b - a
                    progress(done[0], shape[0])

    from concurrent.futures import ThreadPoolExecutor, TimeoutError

    with ThreadPoolExecutor(len(split_ranges(shape[0], device, threads))) as pool:
        futures = [pool.submit(launch, a, b) for a, b in split_ranges(shape[0], device, threads)]
        try:
            for f in futures:
                while True:  # waiting with a timeout lets SIGINT through to this thread
                    try:
                        f.result(timeout=0.2)
                        break
                    except TimeoutError:
                        continue
        except KeyboardInterrupt:
            cancelled.set()
            raise
    return out.numpy()


SDF_SLAB_NODES = 2_000_000  # nodes per launch of the SDF build (a fraction of a second on one core)


def cpu_threads(threads: int = 0) -> int:
    import os

    return threads if threads > 0 else max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                            else (os.cpu_count() or 1))


def split_ranges(n: int, device: str, threads: int = 0) -> list[tuple[int, int]]:
    """[0, n) in one range on a GPU; on the CPU, where warp runs a launch on one thread and
    releases the GIL meanwhile, one range per worker thread."""
    k = 1 if not wp.get_device(device).is_cpu else min(cpu_threads(threads), max(1, n // 64))
    bounds = np.linspace(0, n, k + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def run_parallel(calls) -> None:
    """Call each of `calls` (no arguments), on a thread each when there are several."""
    if len(calls) == 1:
        calls[0]()
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(calls)) as pool:
        for f in [pool.submit(c) for c in calls]:
            f.result()
