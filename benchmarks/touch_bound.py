"""How few touches could bring the contacts' information under the convergence thresholds at best:
the planner's linearized model (`ActionSelector.variance_reduction`: each slide's events observe
n_b . dt + (r_b x n_b) . dw with sigma_P) from a Gaussian prior, the touches chosen with hindsight,
at the object's true placement, every slide its full length, any candidate within reach of the
base (distance alone: no joint limits, no collisions but the hand's tip in the robot's own base
column, `actions.base_keepout_*`, 3 cm in front of the face), slides straight along the tangent plane
(a curved face bends away from them). What it finds is a bound from below for the C of
`convergence.confidence = "information"` as far as its two searches find the best touches; a
real run also waits for S and its checks.

    python benchmarks/touch_bound.py [--object table] [--max-slide 0.08,0.2] [--true-pose X Y Z R P Y]
                                     [--prior-std 0.02 0.03] [--touches 6] [--beam 40]

Prints, per slide length and number of touches k, the worst axis's 1-sigma over its threshold
(theta_V; C holds under 1) for the planner's own greedy choice (its score, best first) and for a
beam search on the worst axis (`--beam` sets kept each step, from every other candidate, a place touched again allowed).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from selfcal_core import se3  # noqa: E402
from selfcal_core.actions import MIN_STANDOFF, ActionSelector, make_candidates  # noqa: E402
from selfcal_core.config import ActionConfig, CalibrationConfig  # noqa: E402
from selfcal_core.objects import builtin_object  # noqa: E402
from selfcal_core.scene import load_scene  # noqa: E402


def updated(P: np.ndarray, J: np.ndarray, sigma: float) -> np.ndarray:
    """The covariance (6, 6) after the events J (K, 6) with noise sigma (Kalman)."""
    A = J @ P @ J.T + sigma**2 * np.eye(len(J))
    return P - P @ J.T @ np.linalg.solve(A, J @ P)


def worst(P: np.ndarray, theta: np.ndarray) -> float:
    return float((np.sqrt(np.diag(P)) / theta).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="table")
    ap.add_argument("--max-slide", default="0.08,0.2", help="slide lengths to compare (m)")
    ap.add_argument("--prior-std", nargs=2, type=float, metavar=("TRANS", "ROT"),
                    help="the prior's 1-sigma per axis (m, rad); default: a re-calibration's floors")
    ap.add_argument("--true-pose", nargs=6, type=float, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
                    help="T_world_base (m, rad); default: the object's placement")
    ap.add_argument("--reach", type=float, default=0.85, help="m from the base a candidate may be")
    ap.add_argument("--touches", type=int, default=6)
    ap.add_argument("--beam", type=int, default=40)
    a = ap.parse_args()
    cfg = CalibrationConfig()
    prior = a.prior_std or (cfg.prior_min_std_trans, cfg.prior_min_std_rot)
    cc, sigma = cfg.convergence, cfg.filter.sigma_p
    theta = np.array([cc.theta_std_trans] * 3 + [cc.theta_std_rot] * 3)
    P0 = np.diag(np.array([prior[0]] * 3 + [prior[1]] * 3) ** 2)
    env = load_scene(a.object).env
    T = builtin_object(a.object).default_T_world_base if a.true_pose is None else se3.pose_from_xyz_rpy(a.true_pose)
    print(f"{a.object}: prior 1-sigma {100 * prior[0]:.1f} cm / {prior[1]:.3f} rad, sigma_P {1e3 * sigma:.0f} mm, "
          f"theta {1e3 * theta[0]:.0f} mm / {theta[3]:.3f} rad; worst axis's 1-sigma / theta after k touches")
    lengths = [float(x) for x in a.max_slide.split(",")]
    print("| k | " + " | ".join(f"greedy {100 * m:.0f} cm | beam {100 * m:.0f} cm" for m in lengths) + " |")
    print("|--:|" + "--:|--:|" * len(lengths))
    rows = [[] for _ in range(a.touches)]
    for max_slide in lengths:
        ac = ActionConfig(max_slide=max_slide)
        cands = make_candidates(env, ac, cfg.sdf, seed=0)
        sel = ActionSelector(cands, ac, np.random.default_rng(0))
        r_base = se3.transform_points(se3.inverse(T), cands.r)
        n_base = se3.quat_rotate(se3.inverse(T)[3:], cands.n)
        # the hand's tip 3 cm in front of the face (the nearest approach start) outside the
        # robot's own base column (actions.base_keepout_*), where the planner never goes
        tip = r_base + MIN_STANDOFF * n_base
        in_column = (np.hypot(tip[:, 0], tip[:, 1]) < ac.base_keepout_radius) & (tip[:, 2] < ac.base_keepout_height)
        reachable = ((np.linalg.norm(r_base, axis=1) < a.reach) & (cands.r[:, 2] > ac.floor_height + 0.02)
                     & ~in_column)
        J = sel.slide_rows(T)
        P = P0
        for k in range(a.touches):  # the planner's greedy choice
            score = np.where(reachable, sel.variance_reduction(T, P, sigma, theta), -np.inf)
            P = updated(P, J[int(np.argmax(score))], sigma)
            rows[k].append(worst(P, theta))
        pool = np.nonzero(reachable)[0][::2]
        beam = [((), P0)]
        for k in range(a.touches):
            grown = sorted(((worst(Q, theta), float(np.sum(np.diag(Q) / theta**2)), seq + (int(i),), Q)
                            for seq, P in beam for i in pool if not seq or i >= seq[-1]
                            for Q in (updated(P, J[i], sigma),)), key=lambda t: t[:2])
            beam = [(t[2], t[3]) for t in grown[:a.beam]]
            rows[k].append(grown[0][0])
    for k, row in enumerate(rows):
        print(f"| {k + 1} | " + " | ".join(f"{x:.2f}" for x in row) + " |")


if __name__ == "__main__":
    main()
