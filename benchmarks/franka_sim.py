"""A whole calibration of the table through the real Franka driver: `selfcal sim-robot` (franky-sim
on 127.0.0.1) beside `selfcal launch --driver franka --robot-ip 127.0.0.1` (six services). Prints
one table row: actions, whether it converged, the error against the simulator's truth, wall time,
robot time, and the peak contact force measured and true. The simulator runs at the robot's real
time: expect 40-60 s an action.

    python benchmarks/franka_sim.py [--particles 20000] [--guess X Y Z ROLL PITCH YAW] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from selfcal_core import se3
from selfcal_core.calibrate import pose_errors
from selfcal_core.objects import BUILTIN_OBJECTS


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--particles", type=int, default=20000)
    p.add_argument("--guess", nargs=6, type=float, default=[-0.72, -0.33, 0.76, 0.0, 0.0, 0.05],
                   metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), help="--initial-guess of the run")
    p.add_argument("--max-actions", type=int, default=60)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    out = args.out or tempfile.mkdtemp(prefix="selfcal-franka-sim-")
    os.makedirs(out, exist_ok=True)
    truth_path = os.path.join(out, "truth.json")
    cli = [sys.executable, "-m", "services.cli"]
    sim = subprocess.Popen([*cli, "sim-robot", "--object", "table", "--truth", truth_path], stdout=subprocess.PIPE,
                           text=True)
    try:
        line = sim.stdout.readline()
        if "connect with" not in line:
            raise SystemExit(f"sim-robot did not start: {line}")
        t0 = time.monotonic()
        run = subprocess.run([*cli, "launch", "--driver", "franka", "--robot-ip", "127.0.0.1", "--object", "table",
                              "--initial-guess", *map(str, args.guess), "--particles", str(args.particles),
                              "--max-actions", str(args.max_actions), "--yes", "--out", os.path.join(out, "run")],
                             capture_output=True, text=True)
        wall = time.monotonic() - t0
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=60)
    result_path = os.path.join(out, "run", "result.json")
    if not os.path.exists(result_path):
        print(run.stdout[-3000:], run.stderr[-3000:])
        return 1
    result = json.load(open(result_path))
    true_peak = json.load(open(truth_path))["max_true_contact_force_n"]
    T_true = BUILTIN_OBJECTS["table"].default_T_world_base
    est = result["estimate"]
    e_t, e_r = pose_errors(np.concatenate([est["xyz"], est["quat_xyzw"]]), T_true)
    e0_t, e0_r = pose_errors(se3.pose_from_xyz_rpy(np.asarray(args.guess)), T_true)
    print("| M | initial error | actions | converged (stop) | error | wall time | robot time | peak force measured / true |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {args.particles} | {e0_t * 100:.1f} cm, {e0_r:.3f} rad | {result['actions']} | "
          f"{result['converged']} ({result['stop_reason']}) | {e_t * 100:.2f} cm, {e_r:.4f} rad | {wall:.0f} s | "
          f"{result.get('sim_time_s', 0.0):.0f} s | {result.get('max_contact_force_n', 0.0):.1f} / {true_peak:.1f} N |")
    print(f"(run folder: {os.path.join(out, 'run')}; launch exit {run.returncode})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
