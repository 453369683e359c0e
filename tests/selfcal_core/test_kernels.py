"""Warp kernels against float64 numpy references, on cpu and (where present) cuda."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
import warp as wp

from selfcal_core import se3
from selfcal_core.config import FilterConfig, SdfConfig
from selfcal_core.environment import Environment, build_sdf
from selfcal_core.particle_filter import FilterModel, ParticleFilter
from selfcal_core.cloud import EndEffectorCloud
from selfcal_core.sdf import FAR_INSIDE, FAR_OUTSIDE, SdfGrid, dequantize, quantize

wp.init()
# cpu needs warp's CPU compiler (the slim device wheel has none), cuda a GPU
DEVICES = (["cpu"] if wp.is_cpu_available() else []) + (["cuda"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(scope="module")
def box_env():
    # 0.4 x 0.3 x 0.2 box centred at (0, 0, 0.1): its exact SDF is known in closed form.
    centre = trimesh.transformations.translation_matrix((0, 0, 0.1))
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2), transform=centre)
    return Environment(box, "box")


def box_sdf(p):
    q = np.abs(np.asarray(p) - np.array([0, 0, 0.1])) - np.array([0.2, 0.15, 0.1])
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(np.max(q, axis=-1), 0)


@pytest.fixture(scope="module")
def box_grid(box_env, tmp_path_factory):
    cfg = SdfConfig(resolution=0.005, truncation=0.08, cache_dir=str(tmp_path_factory.mktemp("sdf")))
    return build_sdf(box_env, cfg, device=DEVICES[0])


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(3)
    # a hand-sized blob of 200 points: a 6 x 20 x 10 cm box surface
    pts = trimesh.sample.sample_surface(trimesh.creation.box(extents=(0.06, 0.2, 0.1)), 200, seed=rng)[0]
    return EndEffectorCloud.from_points(pts + [0, 0, 0.05], cluster_size=16)


def test_sdf_grid_matches_analytic_box(box_grid):
    rng = np.random.default_rng(0)
    lo, hi = box_grid.origin, box_grid.upper
    p = rng.uniform(lo, hi, size=(20000, 3))
    exact = np.clip(box_sdf(p), -box_grid.truncation, box_grid.truncation)
    err = np.abs(box_grid.sample(p) - exact)
    # trilinear interpolation of an exact SDF: error below a cell diagonal, far below near faces
    assert err.max() < math.sqrt(3) * box_grid.resolution
    assert np.median(err) < 0.1 * box_grid.resolution
    # node values are exact up to quantization: 2.4% of Delta at most
    i = rng.integers(0, np.array(box_grid.shape), size=(2000, 3))
    nodes = box_grid.origin + i * box_grid.resolution
    assert box_grid.node_error < 0.025 * box_grid.resolution
    np.testing.assert_allclose(box_grid.nodes(i[:, 0], i[:, 1], i[:, 2]),
                               np.clip(box_sdf(nodes), -0.08, 0.08), atol=box_grid.node_error + 1e-7)


def test_sdf_cache_roundtrip(box_env, box_grid, tmp_path):
    cfg = SdfConfig(resolution=0.005, truncation=0.08, cache_dir=str(tmp_path))
    a = build_sdf(box_env, cfg, device=DEVICES[0])
    b = build_sdf(box_env, cfg, device=DEVICES[0])  # from the cache file
    assert len(list(tmp_path.glob("sdf-*.npz"))) == 1
    np.testing.assert_array_equal(a.dense(), b.dense())
    np.testing.assert_array_equal(a.dense(), box_grid.dense())


def test_sdf_wanted_twice_at_once_is_built_once(box_env, tmp_path, monkeypatch):
    """The estimator and the planner of a launch start together and want the same SDF: the second
    waits for the first's cache file instead of building it too."""
    import threading
    import time

    from selfcal_core import kernels

    built, compute = [], kernels.compute_sdf_grid

    def slow_compute(*args, **kwargs):
        built.append(threading.get_ident())
        time.sleep(0.5)  # long enough for the other one to find no cache file
        return compute(*args, **kwargs)

    monkeypatch.setattr(kernels, "compute_sdf_grid", slow_compute)
    cfg = SdfConfig(resolution=0.01, truncation=0.08, cache_dir=str(tmp_path))
    grids = [None, None]

    def build(i):
        grids[i] = build_sdf(box_env, cfg, device=DEVICES[0])

    threads = [threading.Thread(target=build, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert len(built) == 1, built
    np.testing.assert_array_equal(grids[0].dense(), grids[1].dense())


def sparse_values():
    rng = np.random.default_rng(0)
    shape = (37, 20, 9)  # no axis a multiple of the brick
    x = np.linspace(-1, 1, shape[0])[:, None, None]
    values = np.broadcast_to(0.3 * x, shape) + rng.normal(0, 1e-3, size=shape)
    values[:, :, 8:] = 0.05  # a far-outside layer of bricks (one node of it in the grid) ...
    values[:8, :8, :8] = -0.05  # ... and a far-inside brick
    return values


def test_sparse_grid_holds_the_dense_values_in_less_memory():
    """Every node reads back within node_error of the dense grid of the quantized values, a byte
    each; bricks far from the surface cost 4 bytes."""
    rng = np.random.default_rng(0)
    values = sparse_values()
    shape = values.shape
    grid = SdfGrid.from_values(values, np.zeros(3), 0.01, 0.05)
    q = quantize(values, 0.05)
    got = grid.dense()
    err = np.abs(got.astype(np.float64) - dequantize(q, 0.05))
    # a brick's span is at most 7 sqrt(3) Delta (+ the noise): its stride about 0.13 m / 255 / 1.5 um
    assert 0.0 < err.max() <= grid.node_error - 0.5 * float(dequantize(np.int16(1), 0.05)) + 1e-9
    assert grid.node_error < 0.5 * 7 * math.sqrt(3) * 0.01 / 255 * 1.1
    np.testing.assert_allclose(got, np.clip(values, -0.05, 0.05), atol=grid.node_error)
    assert grid.bricks[0, 0, 0] == FAR_INSIDE and np.all(grid.bricks[:, :, 1] == FAR_OUTSIDE)
    far = 1 + grid.bricks[:, :, 1].size
    assert (grid.bricks >= 0).sum() == len(grid.pool) == len(grid.header) < grid.bricks.size - far
    stored = grid.bricks >= 0
    blocks = np.pad(got, [(0, -n % 8) for n in shape], constant_values=0.05)
    blocks = blocks.reshape(5, 8, 3, 8, 2, 8).transpose(0, 2, 4, 1, 3, 5).reshape(5, 3, 2, 512)[stored]
    assert not np.any(np.all(np.abs(blocks) == np.float32(0.05), axis=1))  # none stored in vain
    assert grid.nbytes < 0.6 * q.nbytes
    want = got
    p = rng.uniform(-0.05, 0.4, size=(500, 3))
    dense = SimpleNamespace(shape=shape, origin=np.zeros(3), resolution=0.01)
    g = np.clip(p / 0.01, 0, np.array(shape) - 1.0)
    i0 = np.minimum(np.floor(g).astype(int), np.array(shape) - 2)
    f = g - i0
    ref = sum(np.prod([f[:, a] if d[a] else 1 - f[:, a] for a in range(3)], axis=0)
              * want[i0[:, 0] + d[0], i0[:, 1] + d[1], i0[:, 2] + d[2]] for d in np.ndindex(2, 2, 2))
    ref += np.linalg.norm(p / 0.01 - g, axis=1) * dense.resolution
    np.testing.assert_allclose(grid.sample(p), ref, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_kernel_samples_the_sparse_grid_as_the_float64_reference(device):
    """Phi~ at points inside cells of one brick (the one-brick path), across brick faces, in far
    bricks and outside the grid: the kernel's trilinear sample of the bricks is SdfGrid.sample."""
    rng = np.random.default_rng(3)
    grid = SdfGrid.from_values(sparse_values(), np.zeros(3), 0.01, 0.05)
    p = rng.uniform(-0.03, 0.4, size=(3000, 3)) * [1.0, 0.55, 0.28]
    p[:1000] = np.round(p[:1000] / 0.08) * 0.08 + rng.normal(0, 0.004, size=(1000, 3))  # near brick faces
    model = FilterModel(grid, EndEffectorCloud.from_points(np.zeros((1, 3))), FilterConfig(particles=10), device)
    X = np.concatenate([p, np.tile([0, 0, 0, 1.0], (len(p), 1))], axis=1)
    got = model.distances(X, se3.IDENTITY[None])[:, 0]
    np.testing.assert_allclose(got, grid.sample(p), atol=2e-6)


def random_particles(rng, m, spread=0.05, rot=0.1):
    center = se3.pose_from_xyz_rpy([0.0, 0.0, 0.0, 0, 0, 0])
    d = rng.normal(size=(m, 6)) * [spread, spread, spread, rot, rot, rot]
    return se3.compose(center, se3.pose_from_xyz_rpy(d))


def random_events(rng, j):
    # hand poses around the box's top, side and beyond the grid
    xyz = rng.uniform([-0.3, -0.25, 0.0], [0.3, 0.25, 0.3], size=(j, 3))
    xyz[0] = [0.35, 0.3, 0.45]  # outside the grid
    return se3.pose_from_xyz_rpy(np.concatenate([xyz, rng.normal(scale=0.5, size=(j, 3))], axis=1))


def reference_distances(grid, cloud, T_world_base, T_base_ee):
    T = se3.compose(T_world_base[:, None, :], T_base_ee[None, :, :])  # (M, J, 7)
    p = se3.transform_points(T[:, :, None, :], cloud.points.astype(np.float64)[None, None])
    return grid.sample(p).min(axis=-1)


@pytest.mark.parametrize("device", DEVICES)
def test_event_distances_match_float64_reference(device, box_grid, cloud):
    rng = np.random.default_rng(1)
    X, G = random_particles(rng, 300), random_events(rng, 7)
    model = FilterModel(box_grid, cloud, FilterConfig(particles=300), device)
    np.testing.assert_allclose(model.distances(X, G), reference_distances(box_grid, cloud, X, G), atol=2e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_the_nearest_point_attains_the_minimum_and_point_distances_sample_it(device, box_grid, cloud):
    """nearest's index is a float64 argmin of the hand's points (up to float32 ties), and
    point_distances samples that point: at the same poses it gives the minimum back, and at other
    poses the float64 reference at that one point."""
    rng = np.random.default_rng(2)
    X, G = random_particles(rng, 40), random_events(rng, 7)
    model = FilterModel(box_grid, cloud, FilterConfig(particles=40), device)
    d, index = model.nearest(X, G)
    T = se3.compose(X[:, None, :], G[None, :, :])  # (M, J, 7)
    every = box_grid.sample(se3.transform_points(T[:, :, None, :], cloud.points.astype(np.float64)[None, None]))
    np.testing.assert_allclose(np.take_along_axis(every, index[..., None], axis=-1)[..., 0], every.min(axis=-1),
                               atol=2e-5)
    np.testing.assert_allclose(d, every.min(axis=-1), atol=2e-5)
    np.testing.assert_allclose(model.point_distances(X[:1], G, index[0]), d[:1], atol=1e-6)
    Y = random_particles(rng, 5)
    T = se3.compose(Y[:, None, :], G[None, :, :])
    want = box_grid.sample(se3.transform_points(T, cloud.points.astype(np.float64)[index[0]][None]))
    np.testing.assert_allclose(model.point_distances(Y, G, index[0]), want, atol=2e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_field_samples_match_the_float64_grid_under_each_pose(device, box_grid, cloud):
    rng = np.random.default_rng(4)
    X = random_particles(rng, 6)
    p = rng.uniform([-0.35, -0.3, -0.05], [0.35, 0.3, 0.4], size=(500, 3))
    model = FilterModel(box_grid, cloud, FilterConfig(particles=10), device)
    want = box_grid.sample(se3.transform_points(X[:, None, :], p[None]))
    np.testing.assert_allclose(model.field_samples(X, p), want, atol=2e-5)


def reference_log_likelihood(d, contact, cfg):
    gauss = -math.log(math.sqrt(2 * math.pi) * cfg.sigma_p) - d**2 / (2 * cfg.sigma_p**2)
    reject = np.where(d < -cfg.delta_p, math.log(cfg.epsilon), 0.0)
    return np.where(contact[None, :] == 1, gauss, reject)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("cull,anchor", [(False, None), (True, None), (True, [0.01, -0.01, 0.0, 0.02, 0, 0.01]),
                                         (True, [0.3, 0.2, -0.1, 0.5, 0, 0])])
def test_log_likelihood_matches_reference(device, cull, anchor, box_grid, cloud):
    rng = np.random.default_rng(2)
    X, G = random_particles(rng, 400), random_events(rng, 9)
    contact = rng.integers(0, 2, size=9)
    contact[0] = 1  # the out-of-grid event as a contact, to hit the far bound
    cfg = FilterConfig(particles=400, cull=cull, delta_p=0.003)
    model = FilterModel(box_grid, cloud, cfg, device)
    parts = _transforms_device(X, device)
    anchor = None if anchor is None else se3.pose_from_xyz_rpy(anchor)  # near the particles, or far from them
    got = model.log_likelihoods(parts, G, contact, anchor).numpy().astype(np.float64)
    d = reference_distances(box_grid, cloud, X, G)
    want = reference_log_likelihood(d, contact, cfg)
    if not cull:
        np.testing.assert_allclose(got, want, atol=2e-3)
        return
    # Culling is exact except for contact events far from the surface, which get the
    # likelihood of a lower bound of d: never below the exact value, and already negligible.
    far = (contact[None, :] == 1) & (d > cfg.far_contact)
    np.testing.assert_allclose(got[~far], want[~far], atol=2e-3)
    assert far.sum() > 0
    assert np.all(got[far] >= want[far] - 1e-3)
    ceiling = -math.log(math.sqrt(2 * math.pi) * cfg.sigma_p) - cfg.far_contact**2 / (2 * cfg.sigma_p**2)
    assert np.all(got[far] <= ceiling + 1e-3)
    # and the rejection/no-rejection split agrees exactly near the threshold
    nc = (contact[None, :] == 0) & np.isfinite(d)
    assert np.array_equal(got[nc] < -1, d[nc] < -cfg.delta_p)


@pytest.mark.parametrize("device", DEVICES)
def test_a_hand_deep_inside_gets_the_exact_likelihood_of_the_truncated_depth(device, box_grid, cloud):
    """Hands in the middle of the box, deeper than the truncation at their deepest points: the
    culled kernel stops at the first point at -truncation (nothing can be deeper) and still gives
    every event the reference's likelihood."""
    rng = np.random.default_rng(7)
    X = random_particles(rng, 300, spread=0.01, rot=0.05)
    G = se3.pose_from_xyz_rpy([[0.0, 0.0, 0.1, 0, 0, yaw] for yaw in rng.uniform(-0.3, 0.3, 5)])
    contact = np.ones(5, dtype=np.int32)
    d = reference_distances(box_grid, cloud, X, G)
    saturated = np.isclose(d, -box_grid.truncation, atol=1e-6)  # the case the early stop takes
    assert saturated.mean() > 0.5 and d.max() < -0.05
    cfg = FilterConfig(particles=300)
    got = FilterModel(box_grid, cloud, cfg, device).log_likelihoods(_transforms_device(X, device), G, contact)
    np.testing.assert_allclose(got.numpy(), reference_log_likelihood(d, contact, cfg), atol=2e-3)


def _transforms_device(T, device):
    return wp.array(T.astype(np.float32), dtype=wp.transform, device=device)


@pytest.mark.parametrize("device", DEVICES)
def test_culled_kernel_is_exact_on_near_surface_events(device, box_grid, cloud):
    # Particles tightly around the truth and hands touching the top: the case culling must
    # get exactly right because every particle is near the surface.
    rng = np.random.default_rng(5)
    X = random_particles(rng, 500, spread=0.004)
    G = se3.pose_from_xyz_rpy([[x, y, 0.2 + 0.002, 0, 0, yaw] for x, y, yaw in rng.uniform(-0.1, 0.1, (6, 3))])
    contact = np.array([1, 1, 0, 1, 0, 1])
    cfg = FilterConfig(particles=500)
    model = FilterModel(box_grid, cloud, cfg, device)
    got = model.log_likelihoods(_transforms_device(X, device), G, contact).numpy()
    want = reference_log_likelihood(reference_distances(box_grid, cloud, X, G), contact, cfg)
    np.testing.assert_allclose(got, want, atol=2e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_anchor_prunes_without_changing_a_bit(device, box_grid, cloud):
    """Converged particles (4 mm, 5 mrad) and an anchor among them: the clusters the anchor's bounds
    skip could not hold the minimum, so every log-likelihood is bit for bit the unanchored one."""
    rng = np.random.default_rng(6)
    X = random_particles(rng, 2000, spread=0.004, rot=0.005)
    # hands at or just above the top (z = 0.2), some touching
    offsets = rng.uniform(-0.1, 0.1, (6, 4)) * [1, 1, 0.05, 1]
    G = se3.pose_from_xyz_rpy([[x, y, 0.2 + z, 0, 0, yaw] for x, y, z, yaw in offsets])
    contact = np.array([1, 1, 0, 1, 0, 1])
    model = FilterModel(box_grid, cloud, FilterConfig(particles=2000), device)
    parts = _transforms_device(X, device)
    plain = model.log_likelihoods(parts, G, contact).numpy()
    for anchor in (X[0], se3.IDENTITY, se3.pose_from_xyz_rpy([0.006, 0, -0.004, 0, 0.004, 0])):
        np.testing.assert_array_equal(model.log_likelihoods(parts, G, contact, anchor).numpy(), plain)
    want = reference_log_likelihood(reference_distances(box_grid, cloud, X, G), contact, FilterConfig())
    np.testing.assert_allclose(plain, want, atol=2e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_the_branch_and_bound_finds_the_full_loops_minimum_bit_for_bit(device, box_grid, cloud):
    """Particles 10 cm and 0.15 rad apart, hands about the top: the branch and bound over clusters
    and points (no anchor) gives every event the likelihood of the loop over all L points, bit
    for bit, but for a contact far off, which gets its bound's (an upper bound)."""
    rng = np.random.default_rng(9)
    X = random_particles(rng, 3000, spread=0.1, rot=0.15)
    offsets = rng.uniform(-0.15, 0.15, (8, 4)) * [1, 1, 0.3, 3]
    G = se3.pose_from_xyz_rpy([[x, y, 0.2 + z, 0, 0, yaw] for x, y, z, yaw in offsets])
    contact = np.array([1, 0, 1, 1, 0, 1, 0, 1])
    parts = _transforms_device(X, device)
    culled = FilterModel(box_grid, cloud, FilterConfig(particles=3000), device).log_likelihoods(parts, G, contact)
    full = FilterModel(box_grid, cloud, FilterConfig(particles=3000, cull=False), device).log_likelihoods(
        parts, G, contact)
    culled, full = culled.numpy(), full.numpy()
    d = reference_distances(box_grid, cloud, X, G)
    far = (contact[None, :] == 1) & (d > FilterConfig().far_contact - 1e-3)
    assert (~far).sum() > 10_000 and (~far & (contact[None, :] == 1)).sum() > 3000
    np.testing.assert_array_equal(culled[~far], full[~far])
    assert np.all(culled[far] >= full[far])


def morton64(cells):
    """(N, 3) int cells in [0, 1024) -> their 30-bit Morton codes, bit by bit."""
    code = np.zeros(len(cells), dtype=np.int64)
    for b in range(10):
        for axis in range(3):
            code |= ((cells[:, axis].astype(np.int64) >> b) & 1) << (3 * b + axis)
    return code


@pytest.mark.parametrize("device", DEVICES)
def test_the_hands_order_sorts_by_where_the_hand_is_and_changes_no_weight(device, box_grid, cloud):
    """The order the weight kernel takes the particles in: by the Morton code of where each puts
    the hand's centre at the middle event (a float64 reference), a permutation whose codes never
    decrease; weighing in it gives every log-likelihood bit for bit."""
    rng = np.random.default_rng(8)
    m = 3000
    X = random_particles(rng, m, spread=0.15, rot=0.15)
    G = se3.pose_from_xyz_rpy([[0.05 * k - 0.1, 0.02, 0.2 + 0.01 * (k == 4), 0, 0, 0.1 * k] for k in range(5)])
    contact = np.array([1, 1, 0, 1, 0])
    model = FilterModel(box_grid, cloud, FilterConfig(particles=m), device)
    parts = _transforms_device(X, device)
    got = {}
    for ordered in (False, True):
        plan = model.plan(m, len(contact), ordered=ordered)
        plan.set_events(G, contact)
        out = wp.empty((m, len(contact)), dtype=wp.float32, device=device)
        got[ordered] = plan.log_likelihoods(parts, X[0], out).numpy()
        if ordered:
            keys, order = plan.keys.numpy()[:m], plan.order.numpy()[:m]
    np.testing.assert_array_equal(got[True], got[False])
    hand = se3.transform_points(se3.compose(X, G[2]), cloud.center.astype(np.float64))
    origin = np.asarray(box_grid.origin, dtype=np.float64)
    cells = np.clip(np.floor((hand - origin) * model.order_inv_cell), 0, 1023).astype(np.int64)
    want = morton64(cells)
    assert sorted(order.tolist()) == list(range(m))
    assert np.all(np.diff(keys) >= 0) and len(np.unique(keys)) > m // 2  # a real spread of codes
    assert np.mean(keys == want[order]) > 0.99  # (float32 rounding may move a hand over a cell's edge)
    # and so does the default (ordered on a GPU only)
    np.testing.assert_array_equal(model.log_likelihoods(parts, G, contact, X[0]).numpy(), got[False])


@pytest.mark.parametrize("device", DEVICES)
def test_exact_mode_matches_analytic_box(device, box_env, cloud):
    rng = np.random.default_rng(4)
    X, G = random_particles(rng, 50), random_events(rng, 5)
    model = FilterModel(None, cloud, FilterConfig(particles=50), device, env=box_env)
    T = se3.compose(X[:, None, :], G[None, :, :])
    want = box_sdf(se3.transform_points(T[:, :, None, :], cloud.points.astype(np.float64)[None, None])).min(-1)
    np.testing.assert_allclose(model.distances(X, G), want, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_motion_model_statistics_and_determinism(device, box_grid, cloud):
    cfg = FilterConfig(particles=20000)
    model = FilterModel(box_grid, cloud, cfg, device)
    center = se3.pose_from_xyz_rpy([0.1, -0.2, 0.3, 2.0, 0.3, -1.0])
    runs = []
    for _ in range(2):
        pf = ParticleFilter(model, seed=7)
        pf.set_particles(np.repeat(center[None], 20000, axis=0))
        pf.step(np.zeros((0, 7)), np.zeros(0), sigma_trans=0.01, sigma_rot=0.02)
        runs.append(pf.particles_numpy())
    np.testing.assert_array_equal(runs[0], runs[1])
    std = np.sqrt(se3.tangent_variance(runs[0], mean=center))
    np.testing.assert_allclose(std, [0.01] * 3 + [0.02] * 3, rtol=0.05)
