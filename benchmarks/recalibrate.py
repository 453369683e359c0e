"""Re-calibration after the object was bumped: calibrate from the usual +-15 cm box, move the object
by 2 cm and 0.02 rad (a random direction of each), then calibrate again with `--prior` the first
result.json. Prints one row per seed: the actions and the error of both runs.

    python benchmarks/recalibrate.py [--object table] [--seeds 5] [--driver kinematic] [--particles 30000]
                                     [--set KEY=VALUE ...] [--again-set KEY=VALUE ...] [--out DIR]

A first run already in --out (its result.json) is used again, so that settings of the
re-calibration alone (--again-set) compare on the same first runs; one whose config differs from a
--set is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from selfcal_core import se3
from selfcal_core.scene import load_scene


def calibrate(out: str, args, *extra: str, again: bool = False) -> dict:
    sets = [x for kv in args.set + (args.again_set if again else []) for x in ("--set", kv)]
    cmd = [sys.executable, "-m", "services.cli", "calibrate", "--object", args.object, "--driver", args.driver,
           "--particles", str(args.particles), "--out", out, "--quiet", *sets, *extra]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if not os.path.exists(os.path.join(out, "result.json")):
        raise SystemExit(f"{' '.join(cmd)} failed: {p.stdout[-2000:]} {p.stderr[-2000:]}")
    return json.load(open(os.path.join(out, "result.json")))


def reuse(path: str, args) -> dict:
    """The first run stored at path, checked against the --set keys and --particles."""
    first = json.load(open(path))
    for kv in args.set + [f"filter.particles={args.particles}"]:
        key, value = kv.split("=", 1)
        stored = first["config"]
        for part in key.split("."):
            stored = stored.get(part, {}) if isinstance(stored, dict) else {}
        if str(stored) != value and not (isinstance(stored, (int, float)) and stored == float(value)):
            raise SystemExit(f"{path}: made with {key} = {stored!r}, not {value}: use another --out")
    return first


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="table")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--driver", default="kinematic")
    p.add_argument("--particles", type=int, default=30000)
    p.add_argument("--shift", nargs=2, type=float, default=[0.02, 0.02], metavar=("TRANS", "ROT"))
    p.add_argument("--out", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config key, for both runs")
    p.add_argument("--again-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config key for the re-calibration only")
    args = p.parse_args()
    root = args.out or tempfile.mkdtemp(prefix="selfcal-recalibrate-")
    T_true = load_scene(args.object).T_world_base_default
    print(f"| seed | first run: actions, error | bumped by | with --prior: actions, converged, error |")
    print("|---|---|---|---|")
    rows = []
    for seed in range(1, args.seeds + 1):
        first_dir = os.path.join(root, f"s{seed}-first")
        if os.path.exists(os.path.join(first_dir, "result.json")):
            first = reuse(os.path.join(first_dir, "result.json"), args)
        else:
            first = calibrate(first_dir, args, "--seed", str(seed))
        rng = np.random.default_rng(100 + seed)
        u, w = rng.normal(size=3), rng.normal(size=3)
        bump = np.concatenate([args.shift[0] * u / np.linalg.norm(u), args.shift[1] * w / np.linalg.norm(w)])
        T_moved = se3.compose(se3.pose_from_xyz_rpy(bump), T_true)  # the object moved: its frame is the world
        tag = "-".join(kv.replace("=", "_") for kv in args.again_set)
        again = calibrate(os.path.join(root, f"s{seed}-again{'-' + tag if tag else ''}"), args, "--seed", str(seed),
                          "--prior", os.path.join(first_dir, "result.json"), "--true-pose",
                          *map(str, se3.xyz_rpy_from_pose(T_moved)), again=True)
        rows.append(again)
        print(f"| {seed} | {first['actions']}, {100 * first['translation_error_m']:.2f} cm "
              f"{first['rotation_error_rad']:.4f} rad | {100 * args.shift[0]:.0f} cm, {args.shift[1]:.2f} rad | "
              f"{again['actions']}, {again['converged']}, {100 * again['translation_error_m']:.2f} cm "
              f"{again['rotation_error_rad']:.4f} rad |", flush=True)
    acts = [r["actions"] for r in rows]
    print(f"with --prior: {np.mean(acts):.1f} actions on average (max {max(acts)}), "
          f"{sum(r['converged'] for r in rows)}/{len(rows)} converged; runs in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
