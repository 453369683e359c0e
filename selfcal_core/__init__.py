"""selfcal_core: touch-based robot-environment self-calibration, the pure library.

No transport, recording or visualization imports here (zenoh, mcap, rerun): services and
replay wrap these handlers."""

from . import se3
from .actions import ActionSelector, Candidates, SlideCommand, make_candidates, plan_slide
from .calibrate import Estimator, Planner, Setup, Verifier, pose_errors, prepare, run_calibration
from .config import (
    ActionConfig,
    CalibrationConfig,
    ConfigError,
    ConvergenceConfig,
    FilterConfig,
    RobotConfig,
    SdfConfig,
    SimConfig,
    load_config,
)
from .convergence import ConvergenceMonitor, Verdict, consistency
from .environment import Environment, SdfGrid, build_sdf, load_environment, load_mesh_file
from .kinematic_sim import ContactEvents, KinematicTouchSimulator
from .objects import BUILTIN_OBJECTS, BuiltinObject, builtin_object
from .particle_filter import FilterModel, ParticleFilter, StepResult, resolve_device
from .robot import EndEffectorCloud, RobotModel

__all__ = [
    "ActionConfig",
    "ActionSelector",
    "BUILTIN_OBJECTS",
    "BuiltinObject",
    "CalibrationConfig",
    "Candidates",
    "ConfigError",
    "ContactEvents",
    "ConvergenceConfig",
    "ConvergenceMonitor",
    "EndEffectorCloud",
    "Environment",
    "Estimator",
    "FilterConfig",
    "FilterModel",
    "KinematicTouchSimulator",
    "ParticleFilter",
    "Planner",
    "RobotConfig",
    "RobotModel",
    "SdfConfig",
    "SdfGrid",
    "Setup",
    "SimConfig",
    "SlideCommand",
    "StepResult",
    "Verdict",
    "Verifier",
    "build_sdf",
    "builtin_object",
    "consistency",
    "load_config",
    "load_environment",
    "load_mesh_file",
    "make_candidates",
    "plan_slide",
    "pose_errors",
    "prepare",
    "resolve_device",
    "run_calibration",
    "se3",
]
