"""`selfcal sim-robot`: a simulated Franka FR3 on 127.0.0.1 for `--driver franka --robot-ip
127.0.0.1` (franky-sim with the object in its scene; services/sim_robot.py)."""

from __future__ import annotations

import threading

from ..stop import stop_on_signals
from ..wire.runspec import UsageError

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("sim-robot", help="a simulated Franka FR3 (franky-sim) on 127.0.0.1 with the object in its "
                                         "scene, for --driver franka --robot-ip 127.0.0.1")
    p.add_argument("--object", default="table", help="built-in object or scene, a mesh file (m) or a scene file "
                                                     "(.toml)")
    p.add_argument("--true-pose", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), type=float,
                   help="T_world_base of the simulated robot (m, rad); default: the object's placement")
    p.add_argument("--truth", metavar="FILE", help="keep the true peak contact force of the arm against anything "
                                                   "but itself, and the two bodies of the largest, in FILE (JSON)")
    p.add_argument("--fault", choices=["reflex"], help="start in a reflex with an error (to test the driver's refusal)")


def run(args) -> int:
    import numpy as np

    from selfcal_core import se3
    from selfcal_core.config import SdfConfig
    from selfcal_core.scene import load_scene

    from ..sim_robot import SimRobot

    if args.true_pose is not None:
        if not np.all(np.isfinite(args.true_pose)):
            raise UsageError(f"--true-pose {args.true_pose}: expected 6 finite numbers")
    try:
        scene = load_scene(args.object)
    except ValueError as exc:
        raise UsageError(f"--object: {exc}") from None
    env = scene.env
    if args.true_pose is not None:
        T_true = se3.pose_from_xyz_rpy(np.asarray(args.true_pose, dtype=np.float64))
    elif scene.T_world_base_default is not None:
        T_true = scene.T_world_base_default
    else:
        raise UsageError(f"--object {args.object}: a mesh file needs --true-pose (where the robot's base is)")
    try:
        sim = SimRobot(env, T_true, SdfConfig(), truth_path=args.truth, fault=args.fault)
    except OSError as exc:  # the protocol's ports taken: another simulator or robot server runs here
        raise UsageError(f"cannot serve the simulated robot on 127.0.0.1: {exc}") from None
    stopped = threading.Event()
    stop_on_signals(stopped)
    print(f"selfcal sim-robot: an FR3 at T_world_base {np.round(se3.xyz_rpy_from_pose(T_true), 4).tolist()} beside "
          f"{env.name}; connect with --driver franka --robot fr3 --robot-ip 127.0.0.1", flush=True)
    sim.serve(stopped.is_set)
    print(f"selfcal sim-robot: stopped; true peak contact force {sim.max_true_force_n:.1f} N", flush=True)
    return 0
