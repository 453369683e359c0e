"""What defines one run, shared by `selfcal calibrate`, `selfcal launch` and every service: the
config, the object, the seed, the simulated robot's true pose and the initial guess. Written to
`spec.json` by the launcher and read by each service with `--spec`, so that processes on two
machines, given the same arguments, run the same calibration."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess

import numpy as np

from selfcal_core import se3
from selfcal_core.config import CalibrationConfig, ConfigError, from_dict, load_config

__all__ = ["RunSpec", "UsageError", "make_spec"]


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


class UsageError(Exception):
    """A bad argument: printed as one line, exit status 2."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    run_id: str
    object: str  # built-in name or mesh path
    seed: int
    driver: str  # kinematic | mujoco
    T_world_base_true: tuple[float, ...]  # (7,) the simulated robot's base (only the driver uses it)
    T_world_base_guess: tuple[float, ...]  # (7,) X_0
    config: dict  # CalibrationConfig.to_dict()
    out: str  # where result.json and run.mcap go

    @property
    def calibration_config(self) -> CalibrationConfig:
        return from_dict(self.config)

    def environment(self):
        from selfcal_core.environment import load_environment

        return load_environment([(self.object, se3.IDENTITY)])

    def make_driver(self, robot, env, on_sample=None, render_dir: str | None = None, should_stop=None):
        """The simulated robot of this run, at its true pose. should_stop() (MuJoCo): abort the
        action under way."""
        config, T_true = self.calibration_config, np.array(self.T_world_base_true)
        if self.driver == "mujoco":
            from selfcal_core.mujoco_sim import MujocoTouchDriver

            return MujocoTouchDriver(robot, env, T_true, config.mujoco, config.contact, config.sdf, self.seed,
                                     on_sample=on_sample, render_dir=render_dir, should_stop=should_stop)
        from selfcal_core.kinematic_sim import KinematicTouchSimulator

        return KinematicTouchSimulator(robot, env, T_true, config.sim, self.seed)

    def run_info(self):
        """The run's RunInfo message (what the planner publishes first and every MCAP starts with)."""
        from . import __version__, codec, topics
        from .proto import selfcal_v1_pb2 as pb

        return pb.RunInfo(run_id=self.run_id, config_json=json.dumps(self.config), seed=self.seed,
                          git_revision=git_revision(), service_versions={s: __version__ for s in topics.SERVICES},
                          object=self.object, T_world_base_guess=codec.encode_pose(self.T_world_base_guess),
                          T_world_base_true=codec.encode_pose(self.T_world_base_true))

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(dataclasses.asdict(self), f, indent=1)

    @classmethod
    def load(cls, path: str) -> "RunSpec":
        try:
            with open(path) as f:
                d = json.load(f)
            return cls(**{k: tuple(v) if k.startswith("T_world") else v for k, v in d.items()})
        except (OSError, json.JSONDecodeError, TypeError) as exc:
            raise UsageError(f"--spec {path}: not a run spec ({exc})") from None


def _floats(values, n: int, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise UsageError(f"{name} needs {n} finite numbers, got {' '.join(map(str, values))}")
    return v


def make_spec(args, overrides: dict, run_id: str, out: str) -> RunSpec:
    """From the calibrate/launch flags (--config, --object, --seed, --driver, --true-pose,
    --initial-error, --initial-guess); refuses an object the robot cannot reach."""
    from selfcal_core.calibrate import reach_radius
    from selfcal_core.environment import load_environment
    from selfcal_core.objects import BUILTIN_OBJECTS
    from selfcal_core.robot import RobotModel

    overrides = dict(overrides)
    if args.initial_error is not None:
        e = _floats(args.initial_error, 2, "--initial-error")
        overrides["initial_error_trans"], overrides["initial_error_rot"] = float(e[0]), float(e[1])
    try:
        config = load_config(args.config, overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    builtin = args.object in BUILTIN_OBJECTS
    if not builtin and not os.path.splitext(args.object)[1]:
        raise UsageError(f"--object {args.object!r}: not a built-in object ({', '.join(BUILTIN_OBJECTS)}) "
                         f"nor a mesh file")
    if args.true_pose is not None:
        T_true = se3.pose_from_xyz_rpy(_floats(args.true_pose, 6, "--true-pose"))
    elif builtin:
        T_true = BUILTIN_OBJECTS[args.object].default_T_world_base
    else:
        raise UsageError(f"--object {args.object}: a mesh file needs --true-pose (where the robot's base is)")
    rng = np.random.default_rng(args.seed)
    if args.initial_guess is not None:
        T_guess = se3.pose_from_xyz_rpy(_floats(args.initial_guess, 6, "--initial-guess"))
    else:
        e = np.array([config.initial_error_trans] * 3 + [config.initial_error_rot] * 3)
        T_guess = se3.compose(T_true, se3.pose_from_xyz_rpy(rng.uniform(-1.0, 1.0, 6) * e))

    env = load_environment([(args.object, se3.IDENTITY)])  # ValueError names the file
    reach = reach_radius(RobotModel.load(config.robot))
    import trimesh

    gap = float(trimesh.proximity.closest_point(env.mesh, T_true[None, :3])[1][0])
    if gap > 0.9 * reach:
        raise UsageError(f"the robot at {np.round(T_true[:3], 3).tolist()} cannot reach {env.name}: its nearest "
                         f"point is {gap:.2f} m away, the hand reaches {reach:.2f} m")
    if env.mesh.contains(T_true[None, :3])[0]:
        raise UsageError(f"the robot base {np.round(T_true[:3], 3).tolist()} is inside {env.name}")
    return RunSpec(run_id, args.object, int(args.seed), args.driver, tuple(map(float, T_true)),
                   tuple(map(float, T_guess)), config.to_dict(), out)
