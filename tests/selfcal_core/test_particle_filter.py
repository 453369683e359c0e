import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.cloud import EndEffectorCloud
from selfcal_core.config import FilterConfig, SdfConfig
from selfcal_core.environment import Environment, build_sdf
import warp as wp

from selfcal_core.particle_filter import FilterModel, ParticleFilter, StepBuffers, WeightedSet

wp.init()
DEVICES = (["cpu"] if wp.is_cpu_available() else []) + (["cuda"] if wp.get_cuda_device_count() > 0 else [])


def ess64(logw):
    w = np.exp(logw - logw.max())
    return w.sum() ** 2 / np.sum(w**2)


def low_variance_resample64(w, u):
    """Probabilistic Robotics, Table 4.4, float64: M indices from the one uniform draw u."""
    cdf = np.cumsum(w / w.sum())
    cdf[-1] = 1.0
    return np.minimum(np.searchsorted(cdf, (u + np.arange(len(w))) / len(w), side="right"), len(w) - 1)


def weighted_set(device, poses, logl):
    parts = wp.array(poses.astype(np.float32), dtype=wp.transform, device=device)
    return WeightedSet(parts, wp.array(logl.astype(np.float32), dtype=wp.float32, device=device), device)


def random_poses(rng, m, spread=0.2):
    base = se3.pose_from_xyz_rpy([0.3, -0.2, 0.8, 0.5, -0.4, 2.9])  # rpy far from 0: no wrap-around at the mean
    return se3.compose(base, se3.pose_from_xyz_rpy(rng.uniform(-spread, spread, size=(m, 6))))


@pytest.mark.parametrize("device", DEVICES)
def test_weighted_statistics_match_float64_reference(device):
    rng = np.random.default_rng(1)
    m = 5000 + 37  # not a multiple of any chunk
    poses = random_poses(rng, m)
    logl = (-rng.exponential(20.0, size=m)).astype(np.float32).astype(np.float64)
    ws = weighted_set(device, poses, logl)
    ws.set_exponent(0.3)
    w = np.exp(0.3 * (logl - logl.max()))
    p32 = poses.astype(np.float32).astype(np.float64)
    mean = se3.weighted_mean(p32, w)
    np.testing.assert_allclose(ws.mean()[:3], mean[:3], atol=1e-6)
    assert se3.geodesic_angle(ws.mean()[3:], mean[3:]) < 1e-6
    np.testing.assert_allclose(ws.covariance(mean), se3.tangent_covariance(p32, w, mean), atol=1e-8, rtol=1e-4)
    assert ws.ess == pytest.approx(ess64(0.3 * logl), rel=1e-9)
    assert ws.lmax == logl.max()


@pytest.mark.parametrize("device", DEVICES)
def test_tempering_exponent_keeps_the_effective_sample_size(device):
    rng = np.random.default_rng(0)
    logl = -rng.exponential(500.0, size=10000)  # a sharp likelihood: ESS of the full step is tiny
    assert ess64(logl) < 100
    ws = weighted_set(device, random_poses(rng, 10000), logl)
    lam = ws.temper(1.0, 500.0)
    assert 0 < lam < 1 and ws.lam == lam
    l32 = logl.astype(np.float32).astype(np.float64)
    assert ess64(lam * l32) >= 500.0
    assert ess64((lam + 1.0 / 1024) * l32) < 500.0  # the largest such lambda, to the grid's resolution
    assert ws.ess == pytest.approx(ess64(lam * l32), rel=1e-6)
    flat = weighted_set(device, random_poses(rng, 10000), logl * 1e-6)
    assert flat.temper(0.4, 500.0) == 0.4  # a flat likelihood goes in one stage


@pytest.mark.parametrize("device", DEVICES)
def test_resampling_matches_the_float64_reference(device):
    # 70001: several groups of chunks on either device (their sums feed the offsets)
    for seed, m in enumerate((3000, 3001, 3002, 3003, 70001)):
        rng = np.random.default_rng(seed)
        logl = np.log(rng.dirichlet(np.ones(m)))
        logl[::7] = -200.0  # weights that are zero in float64 after exp(-200 - max)... almost
        poses = np.zeros((m, 7))
        poses[:, 0] = np.arange(m)  # the particle's index, exact in float32
        poses[:, 6] = 1.0
        # particles of a filter live in its buffers' pair: resampling must write the other one
        buffers = StepBuffers(m, device)
        parts = buffers.pair[seed % 2]
        wp.copy(parts, wp.array(poses.astype(np.float32), dtype=wp.transform, device=device))
        ws = WeightedSet(parts, wp.array(logl.astype(np.float32), dtype=wp.float32, device=device), device, buffers)
        u = np.random.default_rng(seed + 100).uniform()
        out = ws.resample(np.random.default_rng(seed + 100))
        assert out is buffers.pair[1 - seed % 2]
        idx = out.numpy()[:, 0].astype(int)
        w = np.exp(logl.astype(np.float32).astype(np.float64) - logl.max())
        np.testing.assert_array_equal(idx, low_variance_resample64(w, u))
        counts = np.bincount(idx, minlength=m)
        assert np.all(np.abs(counts - m * w / w.sum()) < 1.0 + 1e-9)  # floor or ceil of M w


@pytest.fixture(scope="module")
def box_model_parts(tmp_path_factory):
    env = Environment(trimesh.creation.box(extents=(0.6, 0.6, 0.2),
                                           transform=trimesh.transformations.translation_matrix((0, 0, 0.1))), "box")
    grid = build_sdf(env, SdfConfig(resolution=0.004, truncation=0.08, cache_dir=str(tmp_path_factory.mktemp("c"))),
                     DEVICES[0])  # the slim device wheel has no CPU compiler
    pts = trimesh.sample.sample_surface(trimesh.creation.box(extents=(0.04, 0.04, 0.04)), 100,
                                        seed=np.random.default_rng(0))[0]
    return grid, EndEffectorCloud.from_points(pts)


@pytest.mark.parametrize("device", DEVICES)
def test_progressive_correction_avoids_collapse(box_model_parts, device):
    grid, cloud = box_model_parts
    truth = se3.IDENTITY
    # a small cube touching the top (z = 0.2) at 8 places, reported with joint-free poses
    G = se3.pose_from_xyz_rpy([[x, y, 0.22, 0, 0, 0] for x in (-0.2, 0.0, 0.2) for y in (-0.15, 0.15)])
    contact = np.ones(len(G), dtype=int)
    results = {}
    for frac in (0.0, 0.05):
        model = FilterModel(grid, cloud, FilterConfig(particles=5000, min_ess_fraction=frac), device)
        pf = ParticleFilter(model, seed=3)
        pf.initialize(truth, 0.05, 0.05)
        res = pf.step(G, contact, 1e-4, 1e-4)
        results[frac] = (res, len(np.unique(pf.particles_numpy().round(9), axis=0)))
    (one, distinct_one), (staged, distinct_staged) = results[0.0], results[0.05]
    assert one.stages == 1 and staged.stages > 1
    assert staged.ess >= 0.05 * 5000 * 0.99
    assert distinct_staged > 3 * distinct_one
    # both put the top where it is: z and the tilts are observed by these contacts
    for r in (one, staged):
        off = se3.relative_6vec(truth, r.estimate)
        assert abs(off[2]) < 0.01 and np.all(np.abs(off[3:5]) < 0.03)


@pytest.mark.parametrize("device", DEVICES)
def test_reused_buffers_give_what_fresh_ones_do(box_model_parts, device):
    """A filter reuses its packed launches and buffers from step to step (rebuilding them when
    the number of events changes): each step is bit for bit the step of a fresh filter started
    from the same particles, estimate and random state -- nothing stale leaks between steps."""
    grid, cloud = box_model_parts
    model = FilterModel(grid, cloud, FilterConfig(particles=3000, min_ess_fraction=0.05), device)
    pf = ParticleFilter(model, seed=5)
    pf.initialize(se3.pose_from_xyz_rpy([0.01, -0.02, 0.01, 0.02, 0.0, 0.01]), 0.05, 0.05)
    stages = []
    for j in (6, 3, 3, 0, 6):  # the plan is rebuilt for each new J; J = 0: no weights at all
        G = se3.pose_from_xyz_rpy(np.array([[0.05 * k - 0.1, 0.03 * j - 0.05, 0.22, 0, 0, 0] for k in range(j)])
                                  .reshape(-1, 6))
        contact = (np.arange(j) % 3 != 2).astype(int)
        fresh = ParticleFilter(model, seed=0)
        fresh.set_particles(pf.particles_numpy())
        fresh.estimate, fresh.rng.bit_generator.state = pf.estimate.copy(), pf.rng.bit_generator.state
        got, want = pf.step(G, contact, 1e-3, 1e-3), fresh.step(G, contact, 1e-3, 1e-3)
        np.testing.assert_array_equal(got.estimate, want.estimate)
        np.testing.assert_array_equal(got.covariance, want.covariance)
        assert (got.ess, got.max_log_weight, got.stages) == (want.ess, want.max_log_weight, want.stages)
        np.testing.assert_array_equal(pf.particles_numpy(), fresh.particles_numpy())
        stages.append(got.stages)
    assert max(stages) > 1  # the staged path (resampling into the pair, perturbing back) is covered too


@pytest.mark.parametrize("device", DEVICES)
def test_a_stored_prior_starts_the_particles_from_its_gaussian(box_model_parts, device):
    grid, cloud = box_model_parts
    model = FilterModel(grid, cloud, FilterConfig(particles=20000), device)
    pf = ParticleFilter(model, seed=4)
    A = np.random.default_rng(0).normal(size=(6, 6)) * 0.01
    P = A @ A.T + np.diag([1e-4] * 3 + [4e-4] * 3)
    X0 = se3.pose_from_xyz_rpy([0.1, -0.2, 0.3, 0.2, -0.1, 1.0])
    pf.initialize_gaussian(X0, P)
    v = se3.relative_6vec(X0, pf.particles_numpy())
    assert np.all(np.abs(v.mean(axis=0)) < 4 * np.sqrt(np.diag(P) / 20000))
    np.testing.assert_allclose(np.cov(v.T), P, atol=0.05 * np.abs(P).max())
