"""A recorded run's commands executed again by this tree's MuJoCo driver at the run's true pose:
robot time per action and phase, and the true peak contact force, to compare motion changes on
the same commands (run it in two trees). The commands keep their hops (the arm waits at each
start, as in the run).

    python benchmarks/retime.py RUN.mcap
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from selfcal_core.config import from_dict  # noqa: E402
from selfcal_core.drivers.mujoco import MujocoTouchDriver  # noqa: E402
from selfcal_core.robot import RobotModel  # noqa: E402
from selfcal_core.scene import load_scene  # noqa: E402
from services.wire import codec  # noqa: E402
from services.wire.mcap import read_recording  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", help="a run's run.mcap, made with a simulated arm (its truth recorded)")
    args = p.parse_args()
    rec = read_recording(args.recording)
    if rec.T_world_base_true is None:
        raise SystemExit(f"{args.recording}: no true pose recorded (a real arm's run)")
    cfg = from_dict(rec.config)
    robot = RobotModel.load(cfg.robot)
    driver = MujocoTouchDriver(robot, load_scene(rec.info.object).env, rec.T_world_base_true, cfg.mujoco,
                               cfg.contact, cfg.sdf, seed=int(rec.info.seed))
    phases = ("tare", "transit", "approach", "slide", "retract")
    print("| action | outcome | " + " | ".join(f"{p} (s)" for p in phases) + " | total (s) | true peak (N) |")
    print("|--:|---|" + "--:|" * (len(phases) + 2))
    before: dict[str, float] = {}
    for action, m in sorted(rec.commands.items()):
        outcome = driver.execute(codec.decode_command(m)).outcome
        now = driver.stats()["robot_time_by_phase_s"]
        row = {p: now.get(p, 0.0) - before.get(p, 0.0) for p in phases}
        before = dict(now)
        print(f"| {action} | {outcome} | " + " | ".join(f"{row[p]:.1f}" for p in phases)
              + f" | {sum(row.values()):.1f} | {driver.arm.action_true_force_n:.1f} |", flush=True)
    total = driver.stats()
    t = total["robot_time_by_phase_s"]
    print("| all | | " + " | ".join(f"{t.get(p, 0.0):.1f}" for p in phases)
          + f" | {sum(t.get(p, 0.0) for p in phases):.1f} | {total['max_true_contact_force_n']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
