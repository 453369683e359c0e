"""MuJoCo driver speed: simulated vs wall time per action, one table.

    python benchmarks/bench_mujoco.py

Runs the same five actions on the table at its default placement (three touch-and-slides on the
top, one on the front face, one slide that runs off the side edge) and prints, per action, the
status, events, simulated seconds, wall seconds and the real-time factor. Needs mujoco,
pinocchio and trimesh (not for the device machine)."""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from selfcal_core import se3  # noqa: E402
from selfcal_core.actions import hand_quat
from selfcal_core.types import SlideCommand  # noqa: E402
from selfcal_core.config import CalibrationConfig  # noqa: E402
from selfcal_core.environment import load_environment  # noqa: E402
from selfcal_core.drivers.mujoco import MujocoTouchDriver  # noqa: E402
from selfcal_core.objects import BUILTIN_OBJECTS  # noqa: E402
from selfcal_core.robot import RobotModel  # noqa: E402

# (name, r_world, n_world, slide_world): the table top is at z = 0.75, its side edge at y = 0.4
ACTIONS = [
    ("top, towards the robot", [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0]),
    ("top, sideways", [-0.45, 0.2, 0.75], [0, 0, 1], [0, -1, 0]),
    ("top, off the side edge", [-0.45, 0.35, 0.75], [0, 0, 1], [0, 1, 0]),
    ("front face", [-0.6, 0.0, 0.73], [-1, 0, 0], [0, 1, 0]),
    ("top, centre", [-0.3, -0.1, 0.75], [0, 0, 1], [1, 0, 0]),
]


def main() -> None:
    cfg = CalibrationConfig()
    robot = RobotModel.load(cfg.robot)
    env = load_environment([("table", se3.IDENTITY)])
    T_world_base = BUILTIN_OBJECTS["table"].default_T_world_base
    t0 = time.perf_counter()
    driver = MujocoTouchDriver(robot, env, T_world_base, cfg.mujoco, cfg.contact, cfg.sdf, seed=1)
    print(f"scene build and settle: {time.perf_counter() - t0:.2f} s; timestep {cfg.mujoco.timestep * 1e3:g} ms")
    T_base_world = se3.inverse(T_world_base)
    print("| action | status | events | sim s | wall s | x real time |")
    print("|---|---|--:|--:|--:|--:|")
    total_sim = total_wall = 0.0
    for i, (name, r_w, n_w, d_w) in enumerate(ACTIONS, start=1):
        r = se3.transform_points(T_base_world, np.asarray(r_w, dtype=float))
        n = se3.quat_rotate(T_base_world[3:], np.asarray(n_w, dtype=float))
        d = se3.quat_rotate(T_base_world[3:], np.asarray(d_w, dtype=float))
        cmd = SlideCommand(i, r, n, d, hand_quat(np.asarray(robot.config.approach_axis_ee), n, d, 0.0),
                           0.12, 0.2, 0.08, 0.01)
        t = time.perf_counter()
        ev = driver.execute(cmd)
        wall = time.perf_counter() - t
        sim = driver.last.robot_time_s
        total_sim, total_wall = total_sim + sim, total_wall + wall
        print(f"| {name} | {str(ev.outcome)} | {ev.count} | {sim:.1f} | {wall:.2f} | {sim / wall:.1f} |")
    print(f"| all | | | {total_sim:.1f} | {total_wall:.2f} | {total_sim / total_wall:.1f} |")


if __name__ == "__main__":
    main()
