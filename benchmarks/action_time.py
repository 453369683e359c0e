"""Where one action's robot time goes: two table-top touches under MuJoCo at the true pose, as a
converged estimate plans them (the approach from 6 cm, the transit's slow part 2 cm), the second
from home, or with --hop straight from the first one's start. Prints each motion of the skill
and its robot time (simulated, deterministic: the same on any machine).

    python benchmarks/action_time.py [--hop] [--set mujoco.slide_speed=0.01 ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from selfcal_core import se3  # noqa: E402
from selfcal_core.actions import command_start, hand_quat, hop_via  # noqa: E402
from selfcal_core.config import CalibrationConfig  # noqa: E402
from selfcal_core.drivers.mujoco import MujocoTouchDriver  # noqa: E402
from selfcal_core.environment import load_environment  # noqa: E402
from selfcal_core.objects import BUILTIN_OBJECTS  # noqa: E402
from selfcal_core.robot import RobotModel  # noqa: E402
from selfcal_core.types import SlideCommand  # noqa: E402
from services.cli.common import parse_set  # noqa: E402

MOVES = ("_hold", "_move_joints", "_move_cartesian", "_slide")
# (touch point, normal, slide direction), world frame, on the table's top
TOUCHES = (([-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0]), ([-0.40, 0.1, 0.75], [0, 0, 1], [-1, 0, 0]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hop", action="store_true", help="the second action goes straight from the first one's start")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key")
    args = p.parse_args()
    cfg = CalibrationConfig().replace(**parse_set(args.set))
    T_true = BUILTIN_OBJECTS["table"].default_T_world_base
    robot = RobotModel.load(cfg.robot)
    driver = MujocoTouchDriver(robot, load_environment([("table", se3.IDENTITY)]), T_true, cfg.mujoco,
                               cfg.contact, cfg.sdf, seed=4)
    moves: list[tuple[str, str, float]] = []
    for name in MOVES:  # each motion's robot time, by wrapping the skill's own
        motion = getattr(driver, name)

        def timed(*a, _motion=motion, _name=name, **k):
            t0 = driver.robot_time_s
            out = _motion(*a, **k)
            phase = a[2] if _name == "_move_joints" else a[4] if _name == "_move_cartesian" else a[1] \
                if _name == "_hold" else "slide"
            moves.append((_name.lstrip("_"), phase, driver.robot_time_s - t0))
            return out
        setattr(driver, name, timed)
    T_base_world = se3.inverse(T_true)
    before = None
    print("| action | motion | phase | robot time (s) |\n|--:|---|---|--:|")
    for k, (r, n, d) in enumerate(TOUCHES, start=1):
        r, n, d = (se3.quat_rotate(T_base_world[3:], np.asarray(v, float)) for v in (r, n, d))
        r = r + T_base_world[:3]
        cmd = SlideCommand(k, r, n, d, hand_quat(np.asarray(robot.config.approach_axis_ee), n, d, 0.0), 0.06,
                           cfg.actions.overshoot, cfg.actions.max_slide, cfg.actions.event_spacing, slow_distance=0.02)
        if args.hop and before is not None:
            cmd = dataclasses.replace(cmd, hop_from=before.action, hop_slow_distance=0.02, hop_via_base=hop_via(
                command_start(before, robot.tip_ee), before.n_base, command_start(cmd, robot.tip_ee), cmd.n_base))
        moves.clear()
        t0 = driver.robot_time_s
        events = driver.execute(cmd)
        for motion, phase, t in moves:
            print(f"| {k} | {motion} | {phase} | {t:.2f} |")
        print(f"| {k} | **all** ({events.outcome}, {events.count} events, true peak "
              f"{driver.arm.action_true_force_n:.1f} N) | | **{driver.robot_time_s - t0:.2f}** |")
        before = cmd
    t0 = driver.robot_time_s
    driver.go_home()
    print(f"| | home from the last start | retract | {driver.robot_time_s - t0:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
