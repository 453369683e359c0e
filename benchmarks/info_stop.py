"""A stop that reads the contacts' information, measured on finished runs: after each action, the
filter's estimate then refined on the run's events so far (selfcal_core.refine), and the 1-sigma
that the contacts' information there (plus a stored prior's) gives. The first action at which
every 1-sigma is under convergence.theta_std_* is where such a C would first hold; beside it, the
action at which the particles' C first held and the run stopped, and the errors there against the
simulator's truth. Only what the run knew at each action is used.

    python benchmarks/info_stop.py RUN_DIR [RUN_DIR ...]   # folders holding */run.mcap
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from types import SimpleNamespace

import numpy as np

from selfcal_core.calibrate import event_poses, pose_errors, with_prior
from selfcal_core.config import from_dict
from selfcal_core.particle_filter import FilterModel
from selfcal_core.quality import information_matrix
from selfcal_core.refine import refine_pose
from selfcal_core.robot import RobotModel
from selfcal_core.scene import load_scene
from services.wire import codec
from services.wire.mcap import read_recording


def information_std(path: str) -> tuple[dict, list[dict]]:
    """(result.json beside the recording, per action: its particles' C, the information's
    1-sigma (6,) at the refined estimate and that estimate's errors (m, rad))."""
    rec = read_recording(path)
    result = json.load(open(os.path.join(os.path.dirname(path), "result.json")))
    cfg = from_dict(rec.config)
    robot = RobotModel.load(cfg.robot)
    exact = FilterModel(None, robot.cloud, cfg.filter, "cpu", env=load_scene(rec.info.object).env)
    confident = {h["action"]: h["confident"] for h in result["history"]}
    records, rows = [], []
    for k in sorted(rec.estimates):
        if k in rec.events:
            ev = codec.decode_events(rec.events[k], robot.nq)
            records.append(SimpleNamespace(action=k, T_base_ee=event_poses(robot, ev), contact=ev.contact.astype(bool)))
        T_filter = codec.decode_pose(rec.estimates[k].T_world_base)
        G = np.concatenate([r.T_base_ee[r.contact] for r in records]) if records else np.zeros((0, 7))
        if len(G) < 6:
            continue
        T = refine_pose(exact, T_filter, records, cfg.refine).T_world_base
        info = with_prior(information_matrix(exact, T, G, cfg.filter.sigma_p), cfg)
        rows.append({"action": k, "confident": confident.get(k, False), "std": np.sqrt(np.diag(np.linalg.pinv(info))),
                     "refined": pose_errors(T, rec.T_world_base_true)})
    return result, rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+")
    args = p.parse_args()
    paths = sorted({f for d in args.dirs for f in glob.glob(os.path.join(d, "**", "run.mcap"), recursive=True)})
    if not paths:
        print(f"no run.mcap under {' '.join(args.dirs)}", file=sys.stderr)
        return 1
    print("| run | stopped at | particles' C first | information's C first | refined error there (cm, mrad) |")
    print("|---|--:|--:|--:|---|")
    firsts = []
    for path in paths:
        result, rows = information_std(path)
        cv = from_dict(result["config"]).convergence
        theta = np.array([cv.theta_std_trans] * 3 + [cv.theta_std_rot] * 3)
        c = next((r["action"] for r in rows if r["confident"]), None)
        i = next((r for r in rows if np.all(r["std"] < theta)), None)
        err = "-" if i is None else f"{100 * i['refined'][0]:.2f}, {1e3 * i['refined'][1]:.1f}"
        name = os.path.relpath(os.path.dirname(path))
        first = "-" if i is None else i["action"]
        print(f"| {name} | {result['actions']} | {c or '-'} | {first} | {err} |", flush=True)
        firsts.append((result["actions"], c, None if i is None else i["action"]))
    done = [f for f in firsts if f[2] is not None]
    if done:
        print(f"mean: stopped at {np.mean([f[0] for f in firsts]):.1f}; information's C first at "
              f"{np.mean([f[2] for f in done]):.1f} ({len(done)}/{len(firsts)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
