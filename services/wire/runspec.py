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

from selfcal_core.config import CalibrationConfig, from_dict

__all__ = ["RunSpec", "UsageError"]


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


class UsageError(Exception):
    """A bad argument: printed as one line, exit status 2."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    run_id: str
    object: str  # built-in name or mesh path
    seed: int
    driver: str  # a name of selfcal_core.drivers.DRIVERS
    T_world_base_true: tuple[float, ...] | None  # (7,) a simulated robot's base (only the driver uses it); a real one: None
    T_world_base_guess: tuple[float, ...]  # (7,) X_0
    config: dict  # CalibrationConfig.to_dict()
    out: str  # where result.json and run.mcap go
    robot_ip: str | None = None  # a real arm's address (--robot-ip)
    dry_run: bool = False  # plan and show each action; the arm does not move

    @property
    def calibration_config(self) -> CalibrationConfig:
        return from_dict(self.config)

    def environment(self):
        from selfcal_core.scene import load_scene

        return load_scene(self.object).env

    def setup(self):
        """The run's fixed data (selfcal_core.calibrate.Setup): SDF, candidates, filter model."""
        from selfcal_core.calibrate import prepare
        from selfcal_core.robot import RobotModel

        config = self.calibration_config
        return prepare(config, self.environment(), RobotModel.load(config.robot), np.array(self.T_world_base_guess))

    def make_driver(self, robot=None, env=None, *, on_sample=None, render_dir: str | None = None, should_stop=None):
        """The run's arm (`selfcal_core.drivers`); a simulated one at its true pose. robot, env:
        the run's, when already loaded. should_stop(): abort the action under way."""
        from selfcal_core.drivers import DriverContext, make_driver
        from selfcal_core.robot import RobotModel

        config = self.calibration_config
        ctx = DriverContext(robot or RobotModel.load(config.robot), env or self.environment(), config, self.seed,
                            self.truth, on_sample, should_stop, render_dir, self.robot_ip, self.dry_run)
        return make_driver(self.driver, ctx)

    @property
    def truth(self) -> np.ndarray | None:
        """(7,) T_world_base_true, or None for a real arm."""
        return None if self.T_world_base_true is None else np.array(self.T_world_base_true, dtype=np.float64)

    def run_info(self):
        """The run's RunInfo message (what the planner publishes first and every MCAP starts with)."""
        from .. import __version__
        from . import codec, topics
        from .proto import selfcal_v1_pb2 as pb

        info = pb.RunInfo(run_id=self.run_id, config_json=json.dumps(self.config), seed=self.seed,
                          git_revision=git_revision(), service_versions={s: __version__ for s in topics.SERVICES},
                          object=self.object, T_world_base_guess=codec.encode_pose(self.T_world_base_guess))
        if self.T_world_base_true is not None:
            info.T_world_base_true.CopyFrom(codec.encode_pose(self.T_world_base_true))
        return info

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(dataclasses.asdict(self), f, indent=1)

    @classmethod
    def load(cls, path: str) -> "RunSpec":
        try:
            with open(path) as f:
                d = json.load(f)
            return cls(**{k: tuple(v) if k.startswith("T_world") and v is not None else v for k, v in d.items()})
        except (OSError, json.JSONDecodeError, TypeError) as exc:
            raise UsageError(f"--spec {path}: not a run spec ({exc})") from None
