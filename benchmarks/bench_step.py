"""The whole particle-filter update (Alg. 1 lines 7-12): motion model + weights + normalize +
resample + estimate, one table.

    python benchmarks/bench_step.py [--device cpu|cuda] [--particles 10000,100000,1000000]
                                    [--points 60,600,2000] [--events 1,6,20] [--spread 0.005,0.15]

step = `ParticleFilter.step` with the default FilterConfig (progressive correction on: `stages`
says how many weight evaluations it needed), median of --repeat after a warm-up, synchronized;
weights = the log-weights alone as the step evaluates them (a packed WeightsPlan), anchored at
the set's centre as the step's first stage is (no anchor: without the anchor's pruning);
stats = step minus weights (motion model, tempering, moments, covariance, resampling), for
one-stage steps only (a later stage weighs particles the earlier one moved, at another cost than
the weights column's). The check runs one stage without motion noise and compares with float64
numpy: the log-weights on a subsample (|dlogw|) and the estimate from the device's weights
(|dt| in m, |dR| in rad). numpy64 = the same step in float64 numpy (weights on a subsample,
scaled to M). Needs only numpy and warp (the same table-top grid and Panda cloud as
bench_weights.py), so it runs on the device machine too."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import warp as wp  # noqa: E402

from bench_weights import box_grid, hand_cloud, numpy_log_weights, packed_weights, timed  # noqa: E402
from selfcal_core import se3  # noqa: E402
from selfcal_core.config import FilterConfig  # noqa: E402
from selfcal_core.particle_filter import FilterModel, ParticleFilter, _transforms  # noqa: E402


def profile(fn, device):
    """GPU time of each kernel and copy in one call of fn (warp's activity timing), against its wall time."""
    fn()
    wp.synchronize_device(device)
    t = time.perf_counter()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    fn()
    results = wp.timing_end()
    wall = time.perf_counter() - t
    by_name: dict[str, list[float]] = {}
    for r in results:
        by_name.setdefault(r.name, []).append(r.elapsed)
    rows = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))
    gpu = sum(sum(v) for v in by_name.values())
    print(f"    profile: wall {wall * 1e3:.2f} ms, GPU busy {gpu:.2f} ms over {len(results)} activities")
    for name, ms in rows:
        print(f"      {sum(ms):8.3f} ms  x{len(ms):<3d} {name}")
    # and where the host spends its time meanwhile (Python's own profiler, over 5 calls)
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(5):
        fn()
    wp.synchronize_device(device)
    prof.disable()
    st = pstats.Stats(prof)
    top = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:12]
    print("    host, per call (tottime; waits for the device or for worker threads show as C calls):")
    for (file, line, func), (_cc, _nc, tt, _ct, _callers) in top:
        print(f"      {tt / 5 * 1e3:8.3f} ms  {os.path.basename(file)}:{line}({func})")


def numpy_stats(X, logl):
    """Normalize, estimate and resample in float64 numpy (the reference of the stats stages)."""
    w = np.exp(logl - logl.max())
    w /= w.sum()
    mean = se3.weighted_mean(X, w)
    cov = se3.tangent_covariance(X, w, mean)
    cdf = np.cumsum(w)
    idx = np.minimum(np.searchsorted(cdf, (0.5 + np.arange(len(w))) / len(w), side="right"), len(w) - 1)
    return mean, cov, X[idx]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--particles", default="10000,100000")
    ap.add_argument("--points", default="60,600,2000")
    ap.add_argument("--events", default="1,6,20")
    ap.add_argument("--spread", default="0.005,0.15", help="particle spread (m and rad per axis)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--numpy-sample", type=int, default=300, help="particles the numpy weights evaluate")
    ap.add_argument("--profile", action="store_true", help="after each row, the GPU time of every kernel of one step")
    a = ap.parse_args()
    wp.init()
    grid = box_grid()
    rng = np.random.default_rng(1)
    T_true = se3.pose_from_xyz_rpy([-0.75, 0.05, 0.75, 0, 0, 0])
    print(f"device {a.device} ({wp.get_device(a.device).name}); warp {wp.config.version}; "
          f"table-top SDF {grid.shape} at {grid.resolution * 1e3:.0f} mm")
    print(f"| {'M':>8} | {'L':>5} | {'J':>3} | {'spread':>6} | {'step ms':>9} | {'stages':>6} | {'weights ms':>10} | "
          f"{'no anchor ms':>12} | {'stats ms':>8} | {'numpy64 s':>9} | {'max dlogw':>9} | {'d est m':>8} | "
          f"{'d est rad':>9} |")
    print("|" + "|".join("-" * (w + 2) for w in (8, 5, 3, 6, 9, 6, 10, 12, 8, 9, 9, 8, 9)) + "|")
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
                    model = FilterModel(grid, cloud, FilterConfig(particles=M), a.device)
                    pf = ParticleFilter(model, seed=0)
                    stages = []

                    def step():
                        pf.particles, pf.estimate = parts, T_true  # the last estimate: the set's centre
                        stages.append(pf.step(G, contact, 0.002, 0.002).stages)

                    t_step = timed(step, a.device, a.repeat)
                    t_w = timed(packed_weights(model, parts, G, contact, T_true), a.device, a.repeat)
                    t_w0 = timed(packed_weights(model, parts, G, contact, None), a.device, a.repeat)
                    if a.profile:
                        profile(step, a.device)
                    n_st = int(np.median(stages))
                    # the check: one stage, no motion noise, against float64 numpy
                    one = ParticleFilter(FilterModel(grid, cloud, FilterConfig(particles=M, min_ess_fraction=0.0),
                                                     a.device), seed=0)
                    one.particles = parts
                    est = one.step(G, contact, 0.0, 0.0).estimate
                    logl = model.log_weights(parts, G, contact).numpy().astype(np.float64)
                    X32 = parts.numpy().astype(np.float64)
                    t = time.perf_counter()
                    ref_mean, _, _ = numpy_stats(X32, logl)
                    t_stats_np = time.perf_counter() - t
                    sub = min(M, a.numpy_sample)
                    t = time.perf_counter()
                    ref = numpy_log_weights(grid, cloud, X32[:sub], G, contact, FilterConfig())
                    t_np = (time.perf_counter() - t) * M / sub + t_stats_np
                    ok = ref > -30.0  # culling gives hopeless far contacts the likelihood of their bound
                    dlogw = float(np.max(np.abs(logl[:sub][ok] - ref[ok]))) if ok.any() else 0.0
                    dt = float(np.linalg.norm(est[:3] - ref_mean[:3]))
                    stats = f"{(t_step - t_w) * 1e3:.2f}" if n_st == 1 else "-"
                    dr = float(se3.geodesic_angle(est[3:], ref_mean[3:]))
                    print(f"| {M:>8} | {L:>5} | {J:>3} | {spread:>6.3f} | {t_step * 1e3:>9.2f} | {n_st:>6} | "
                          f"{t_w * 1e3:>10.2f} | {t_w0 * 1e3:>12.2f} | {stats:>8} | "
                          f"{t_np:>9.2f} | {dlogw:>9.1e} | {dt:>8.1e} | {dr:>9.1e} |", flush=True)


if __name__ == "__main__":
    main()
