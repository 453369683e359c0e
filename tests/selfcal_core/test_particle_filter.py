import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.cloud import EndEffectorCloud
from selfcal_core.config import FilterConfig, SdfConfig
from selfcal_core.environment import Environment, build_sdf
from selfcal_core.particle_filter import FilterModel, ParticleFilter, _ess, tempering_exponent


def test_tempering_exponent_keeps_the_effective_sample_size():
    rng = np.random.default_rng(0)
    logl = -rng.exponential(500.0, size=10000)  # a sharp likelihood: ESS of the full step is tiny
    assert _ess(logl) < 100
    lam = tempering_exponent(logl, 1.0, 500.0)
    assert 0 < lam < 1
    assert _ess(lam * logl) >= 500.0
    assert _ess(min(1.0, lam * 1.05) * logl) < 500.0 * 1.01  # the largest such lambda, to bisection precision
    assert tempering_exponent(logl * 1e-6, 0.4, 500.0) == 0.4  # a flat likelihood goes in one stage


@pytest.fixture(scope="module")
def box_model_parts(tmp_path_factory):
    env = Environment(trimesh.creation.box(extents=(0.6, 0.6, 0.2),
                                           transform=trimesh.transformations.translation_matrix((0, 0, 0.1))), "box")
    grid = build_sdf(env, SdfConfig(resolution=0.004, truncation=0.08, cache_dir=str(tmp_path_factory.mktemp("c"))))
    pts = trimesh.sample.sample_surface(trimesh.creation.box(extents=(0.04, 0.04, 0.04)), 100,
                                        seed=np.random.default_rng(0))[0]
    return grid, EndEffectorCloud.from_points(pts)


def test_progressive_correction_avoids_collapse(box_model_parts):
    grid, cloud = box_model_parts
    truth = se3.IDENTITY
    # a small cube touching the top (z = 0.2) at 8 places, reported with joint-free poses
    G = se3.pose_from_xyz_rpy([[x, y, 0.22, 0, 0, 0] for x in (-0.2, 0.0, 0.2) for y in (-0.15, 0.15)])
    contact = np.ones(len(G), dtype=int)
    results = {}
    for frac in (0.0, 0.05):
        model = FilterModel(grid, cloud, FilterConfig(particles=5000, min_ess_fraction=frac), "cpu")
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
