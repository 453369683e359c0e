"""selfcal_core: touch-based robot-environment self-calibration, the pure library.

No transport, recording or visualization imports here (zenoh, mcap, rerun): services and
replay wrap these handlers. The public names below are loaded on first use, so that the filter
(`selfcal_core.particle_filter`, `.kernels`, `.sdf`, `.cloud`, `.se3`, `.config`) imports with
numpy and warp alone -- as on a GPU machine without the mesh and robotics libraries."""

from __future__ import annotations

import importlib

# public name -> the module that defines it
_EXPORTS = {
    "ActionConfig": "config",
    "ActionRecord": "types",
    "ActionSelector": "actions",
    "Assessment": "quality",
    "BUILTIN_OBJECTS": "objects",
    "BuiltinObject": "objects",
    "CalibrationConfig": "config",
    "Candidates": "actions",
    "Choice": "calibrate",
    "ConfigError": "config",
    "ContactEvents": "types",
    "ConvergenceConfig": "config",
    "ConvergenceMonitor": "convergence",
    "DRIVERS": "drivers",
    "DriverContext": "drivers",
    "EndEffectorCloud": "cloud",
    "Environment": "environment",
    "EstimationLoop": "calibrate",
    "Estimator": "calibrate",
    "FilterConfig": "config",
    "FilterModel": "particle_filter",
    "KinematicTouchSimulator": "drivers.kinematic",
    "MujocoTouchDriver": "drivers.mujoco",
    "Outcome": "types",
    "OutcomeKind": "types",
    "ParticleFilter": "particle_filter",
    "Planner": "calibrate",
    "QualityConfig": "config",
    "RobotConfig": "config",
    "RobotModel": "robot",
    "RobotState": "types",
    "RunControl": "calibrate",
    "Scene": "scene",
    "SdfConfig": "config",
    "SdfGrid": "sdf",
    "Setup": "calibrate",
    "SimConfig": "config",
    "SlideCommand": "types",
    "StepResult": "particle_filter",
    "TouchDriver": "drivers",
    "TouchSlideSkill": "drivers.skill",
    "Verdict": "types",
    "Verifier": "calibrate",
    "assess_run": "calibrate",
    "build_sdf": "environment",
    "builtin_object": "objects",
    "consistency": "convergence",
    "load_config": "config",
    "load_environment": "environment",
    "load_mesh_file": "environment",
    "load_scene": "scene",
    "make_candidates": "actions",
    "make_driver": "drivers",
    "plan_slide": "actions",
    "pose_errors": "calibrate",
    "prepare": "calibrate",
    "resolve_device": "particle_filter",
    "run_calibration": "calibrate",
}

__all__ = sorted([*_EXPORTS, "se3"])


def __getattr__(name: str):
    if name == "se3":
        return importlib.import_module(".se3", __name__)
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'selfcal_core' has no attribute {name!r}")


def __dir__():
    return __all__
