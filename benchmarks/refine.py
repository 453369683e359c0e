"""The least-squares refinement (selfcal_core.refine) on recorded runs: for each run.mcap under
the folders given (`selfcal bench accuracy --out DIR` makes them), the filter's last estimate and
its refinement on the run's own events, both against the simulator's truth. Prints one table
row per object and one for all, and the runs where refinement made the error worse.

    python benchmarks/refine.py DIR [DIR ...] [--set refine.KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from types import SimpleNamespace

import numpy as np

from selfcal_core import se3
from selfcal_core.calibrate import event_poses, pose_errors
from selfcal_core.config import from_dict
from selfcal_core.particle_filter import FilterModel
from selfcal_core.refine import refine_pose
from selfcal_core.robot import RobotModel
from selfcal_core.scene import load_scene
from services.wire import codec
from services.wire.mcap import read_recording


def refine_recording(path: str, overrides: dict) -> dict | None:
    rec = read_recording(path)
    T_true = rec.T_world_base_true
    if T_true is None or not rec.estimates:
        return None
    cfg = from_dict(rec.config).replace(**overrides)
    robot = RobotModel.load(cfg.robot)
    env = load_scene(rec.info.object).env
    records = []
    for k in sorted(rec.events):
        ev = codec.decode_events(rec.events[k], robot.nq)
        records.append(SimpleNamespace(action=k, T_base_ee=event_poses(robot, ev), contact=ev.contact.astype(bool)))
    T_filter = codec.decode_pose(rec.estimates[max(rec.estimates)].T_world_base)
    exact = FilterModel(None, robot.cloud, cfg.filter, "cpu", env=env)
    r = refine_pose(exact, T_filter, records, cfg.refine)
    before, after = pose_errors(T_filter, T_true), pose_errors(r.T_world_base, T_true)
    return {"object": rec.info.object, "seed": int(rec.info.seed), "path": path, "before": before, "after": after,
            "rms_before": r.rms_before, "rms_after": r.rms_after, "at_bound": r.at_bound, "contacts": r.contacts}


def _row(name: str, runs: list[dict]) -> str:
    def stat(key, i, scale):
        v = np.array([r[key][i] for r in runs]) * scale
        return f"{v.mean():.2f} ± {v.std():.2f} (max {v.max():.2f})"

    better = sum(r["after"][0] < r["before"][0] for r in runs)
    rms = lambda k: np.mean([r[k] for r in runs]) * 1e3  # noqa: E731
    return (f"| {name} | {len(runs)} | {stat('before', 0, 100)} | {stat('after', 0, 100)} | "
            f"{stat('before', 1, 1e3)} | {stat('after', 1, 1e3)} | {rms('rms_before'):.2f} → {rms('rms_after'):.2f} | "
            f"{better}/{len(runs)} |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+")
    p.add_argument("--set", action="append", default=[], metavar="refine.KEY=VALUE")
    args = p.parse_args()
    overrides = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        overrides[k] = float(v) if k != "refine.max_iterations" else int(v)
    paths = sorted({f for d in args.dirs for f in glob.glob(os.path.join(d, "**", "run.mcap"), recursive=True)})
    runs = [r for r in (refine_recording(f, overrides) for f in paths) if r is not None]
    if not runs:
        print("no recordings with a truth found", file=sys.stderr)
        return 1
    print("| object | runs | translation before (cm) | after (cm) | rotation before (mrad) | after (mrad) | "
          "contact RMS (mm) | better |")
    print("|---|---|---|---|---|---|---|---|")
    for obj in sorted({r["object"] for r in runs}):
        print(_row(obj, [r for r in runs if r["object"] == obj]))
    print(_row("all", runs))
    for r in runs:
        if r["after"][0] > r["before"][0] + 1e-4 or r["at_bound"]:
            print(f"worse or at the bound: {r['object']} seed {r['seed']}: {100 * r['before'][0]:.2f} -> "
                  f"{100 * r['after'][0]:.2f} cm (at bound {r['at_bound']}) {r['path']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
