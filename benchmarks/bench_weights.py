"""Particle weight evaluation (the hot path: M particles x J events x L points), one table.

    python benchmarks/bench_weights.py [--device cpu|cuda] [--particles 10000,100000] [--points 60,600]
                                       [--events 6] [--spread 0.005,0.15] [--object top|block]

Compares, on the same inputs: the warp kernel with culling and an anchor (the pose the filter
passes: its last estimate, here the particles' centre), with culling alone, without culling, and
a vectorized float64 numpy implementation of the same equations (on a subsample, scaled up), and
checks that they agree (the anchored weights bit for bit with the culled ones). The kernels are
timed as a filter step launches them (`packed_weights`: a WeightsPlan made and its events
uploaded once, then each call launches into one output array). Needs only numpy
and warp (the SDF here is an analytic box sampled on a grid, the hand the Panda's saved cloud),
so it runs on the device machine too."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import warp as wp  # noqa: E402

from selfcal_core import se3  # noqa: E402
from selfcal_core.config import FilterConfig  # noqa: E402
from selfcal_core.sdf import SdfGrid  # noqa: E402
from selfcal_core.particle_filter import FilterModel, _transforms  # noqa: E402
from selfcal_core.cloud import EndEffectorCloud  # noqa: E402


# box centre and half extents (m), world frame: the hands of the events touch the top of either
OBJECTS = {"top": ((0.0, 0.0, 0.74), (0.6, 0.4, 0.01)),  # a 1.2 x 0.8 m table top, 2 cm thick
           "block": ((-0.3, 0.05, 0.5), (0.25, 0.2, 0.25))}  # a 50 x 40 x 50 cm solid block (a nightstand)


def box_grid(kind="top", resolution=0.002, truncation=0.05) -> SdfGrid:
    """A box's SDF on a dense grid over it plus 5 cm (OBJECTS)."""
    centre, half = (np.asarray(v) for v in OBJECTS[kind])
    lo, hi = centre - half - 0.05, centre + half + 0.05
    shape = np.ceil((hi - lo) / resolution).astype(int) + 1
    axes = [lo[i] + np.arange(shape[i]) * resolution for i in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    q = np.abs(P - centre) - half
    d = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    return SdfGrid.from_values(d, lo, resolution, truncation)


def hand_cloud(points: int) -> EndEffectorCloud:
    """The Panda hand's P^e as selfcal_core.robot samples it (saved in data/, so that the device
    machine, which has no pinocchio or trimesh, gets the same points)."""
    path = os.path.join(os.path.dirname(__file__), "data", f"panda_hand_L{points}.npy")
    if not os.path.isfile(path):
        raise SystemExit(f"{path}: no saved Panda cloud for L={points} (have 60, 600, 2000)")
    return EndEffectorCloud.from_points(np.load(path))


def numpy_log_weights(grid, cloud, X, G, contact, cfg):
    T = se3.compose(X[:, None, :], G[None, :, :])
    d = grid.sample(se3.transform_points(T[:, :, None, :], cloud.points.astype(np.float64)[None, None])).min(-1)
    gauss = -math.log(math.sqrt(2 * math.pi) * cfg.sigma_p) - d**2 / (2 * cfg.sigma_p**2)
    rej = np.where(d < -cfg.delta_p, math.log(cfg.epsilon), 0.0)
    return np.where(contact[None] == 1, gauss, rej).sum(axis=1)


def timed(fn, device, repeat=3):
    """Median wall time of fn() over `repeat` calls after a warm-up, each synchronized."""
    fn()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def packed_weights(model, particles, T_base_ee, contact, anchor):
    """The log-weights as a filter step evaluates them: a WeightsPlan made once, its events
    uploaded, then each call launches the kernels into one output array."""
    plan = model.plan(particles.shape[0], len(contact))
    plan.set_events(T_base_ee, contact)
    out = wp.empty(particles.shape[0], dtype=wp.float32, device=model.device)
    return lambda: plan.log_weights(particles, anchor, out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--particles", default="10000,100000")
    ap.add_argument("--points", default="60,600,2000")
    ap.add_argument("--events", default="6")
    ap.add_argument("--spread", default="0.005,0.15", help="particle spread (m and rad per axis)")
    ap.add_argument("--numpy-sample", type=int, default=2000, help="particles the numpy reference evaluates")
    ap.add_argument("--object", default="top", choices=sorted(OBJECTS),
                    help="top: a thin table top; block: a solid block, where the hands of spread particles lie deep")
    a = ap.parse_args()
    wp.init()
    grid = box_grid(a.object)
    rng = np.random.default_rng(1)
    T_true = se3.pose_from_xyz_rpy([-0.75, 0.05, 0.75, 0, 0, 0])
    print(f"device {a.device}; {a.object} SDF {grid.shape} at {grid.resolution * 1e3:.0f} mm")
    print(f"{'M':>8} {'L':>5} {'J':>3} {'spread':>7} | {'anchored s':>10} {'culled s':>9} {'full s':>9} "
          f"{'numpy64 s':>10} | {'speed-up':>8} {'same bits':>9} {'max |dlogw|':>11}")
    for L in map(int, a.points.split(",")):
        cloud = hand_cloud(L)
        for J in map(int, a.events.split(",")):
            # hands pointing down, touching the top along a slide; the last event lost contact
            G = se3.pose_from_xyz_rpy([[0.45 + 0.01 * j, 0.0, 0.113 + (0.01 if j == J - 1 else 0.0), math.pi, 0, 0]
                                       for j in range(J)])
            contact = np.array([1] * (J - 1) + [0]) if J > 1 else np.array([1])
            for M in map(int, a.particles.split(",")):
                for spread in map(float, a.spread.split(",")):
                    X = se3.compose(T_true, se3.pose_from_xyz_rpy(rng.uniform(-1, 1, (M, 6)) * spread))
                    parts = _transforms(X, a.device)
                    res = {}
                    for key, cull, anchor in (("anchored", True, T_true), ("culled", True, None),
                                              ("full", False, None)):
                        model = FilterModel(grid, cloud, FilterConfig(particles=M, cull=cull), a.device)
                        res[key] = (timed(packed_weights(model, parts, G, contact, anchor), a.device),
                                    model.log_weights(parts, G, contact, anchor).numpy().astype(np.float64))
                    sub = min(M, a.numpy_sample)
                    t = time.perf_counter()
                    ref = numpy_log_weights(grid, cloud, X[:sub], G, contact, FilterConfig())
                    t_np = (time.perf_counter() - t) * M / sub
                    # culling replaces only hopeless far-contact weights by their (larger) bound
                    ok = ref > -30.0
                    err = float(np.max(np.abs(res["anchored"][1][:sub][ok] - ref[ok]))) if ok.any() else 0.0
                    same = bool(np.array_equal(res["anchored"][1], res["culled"][1]))
                    print(f"{M:>8} {L:>5} {J:>3} {spread:>7.3f} | {res['anchored'][0]:>10.3f} "
                          f"{res['culled'][0]:>9.3f} {res['full'][0]:>9.3f} {t_np:>10.2f} | "
                          f"{res['full'][0] / res['anchored'][0]:>7.1f}x {str(same):>9} {err:>11.2e}")


if __name__ == "__main__":
    main()
