"""Where the known environment comes from: a built-in object, a mesh file, or a scene file
(TOML) that places several objects -- built-ins, mesh files, boxes, cylinders -- in one world
frame, as a workcell has them (a table with a box and a fixture on it). The calibrated pose is
the robot's base in that frame.

A scene file::

    name = "bench cell"                                # optional; default: the file's name
    robot_base = [-0.75, -0.30, 0.75, 0.0, 0.0, 0.0]   # optional: a simulated robot's T_world_base

    [[object]]
    mesh = "table"                  # a built-in object, or a mesh file (relative to this file)
    pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # T_world_object: x y z (m), roll pitch yaw (rad)

    [[object]]
    box = [0.20, 0.15, 0.10]        # its sides (m), centred at its pose
    pose = [-0.35, 0.0, 0.80, 0.0, 0.0, 0.3]

    [[object]]
    cylinder = [0.03, 0.12]         # radius, height (m), centred at its pose, along its z
    pose = [-0.20, -0.25, 0.81, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np
import trimesh

from . import se3
from .environment import Environment, load_environment

__all__ = ["BUILTIN_SCENES", "Scene", "load_scene", "scene_names"]

_SCENE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "scenes")
BUILTIN_SCENES = {"workcell": os.path.join(_SCENE_DIR, "workcell.toml")}
_SHAPES = ("mesh", "box", "cylinder")
_MAX_SIDE = 10.0  # m: as environment.MAX_EXTENT, a box or cylinder larger than this is a unit mistake


@dataclass(frozen=True)
class Scene:
    """env: the union of the scene's objects (world frame). T_world_base_default (7,): where a
    simulated robot stands unless told otherwise; None where the source does not say (a bare
    mesh file)."""

    env: Environment
    T_world_base_default: np.ndarray | None


def scene_names() -> list[str]:
    """The names --object takes besides mesh and scene files."""
    from .objects import BUILTIN_OBJECTS

    return [*BUILTIN_OBJECTS, *BUILTIN_SCENES]


def load_scene(source: str) -> Scene:
    """A built-in object or scene by name, a scene file (.toml) or a mesh file. ValueError names
    the source and what was wrong with it."""
    from .objects import BUILTIN_OBJECTS

    if source in BUILTIN_OBJECTS:
        return Scene(load_environment([(source, se3.IDENTITY)]), BUILTIN_OBJECTS[source].default_T_world_base)
    if source in BUILTIN_SCENES:
        return _load_scene_file(BUILTIN_SCENES[source], source)
    if source.lower().endswith(".toml"):
        return _load_scene_file(source, None)
    if not os.path.splitext(source)[1]:
        raise ValueError(f"{source!r} is not a built-in object or scene ({', '.join(scene_names())}), nor a mesh "
                         f"or scene (.toml) file")
    return Scene(load_environment([(source, se3.IDENTITY)]), None)


def _load_scene_file(path: str, name: str | None) -> Scene:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    if not os.path.isfile(path):
        raise ValueError(f"scene file {path!r} does not exist")
    try:
        with open(path, "rb") as f:
            values = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"scene file {path!r} is not valid TOML: {exc}") from None
    unknown = sorted(set(values) - {"name", "robot_base", "object"})
    if unknown:
        raise ValueError(f"scene file {path!r}: unknown key {unknown[0]!r} (keys: name, robot_base, [[object]])")
    objects = values.get("object")
    if not isinstance(objects, list) or not objects:
        raise ValueError(f"scene file {path!r} places no objects: expected [[object]] tables, each with one of "
                         f"{', '.join(_SHAPES)} and a pose")
    label = values.get("name", name or os.path.splitext(os.path.basename(path))[0])
    if not isinstance(label, str) or not label:
        raise ValueError(f"scene file {path!r}: name = {label!r}, expected a non-empty string")
    here = os.path.dirname(os.path.abspath(path))
    parts = [_part(entry, f"scene file {path!r}: object {k + 1}", here) for k, entry in enumerate(objects)]
    base = None
    if "robot_base" in values:
        base = se3.pose_from_xyz_rpy(_six(values["robot_base"], f"scene file {path!r}: robot_base"))
    try:  # last: the union of the meshes is the costly step
        env = load_environment(parts)
    except ValueError as exc:  # a mesh file's (it names the file)
        raise ValueError(f"scene file {path!r}: {exc}") from None
    return Scene(dataclasses.replace(env, name=label), base)


def _part(entry, what: str, here: str) -> tuple[str | trimesh.Trimesh, np.ndarray]:
    """One [[object]] as load_environment's (source, T_world_object)."""
    from .objects import BUILTIN_OBJECTS

    if not isinstance(entry, dict):
        raise ValueError(f"{what}: expected a table with one of {', '.join(_SHAPES)} and a pose, got {entry!r}")
    unknown = sorted(set(entry) - {*_SHAPES, "pose"})
    if unknown:
        raise ValueError(f"{what}: unknown key {unknown[0]!r} (keys: {', '.join(_SHAPES)}, pose)")
    shapes = [k for k in _SHAPES if k in entry]
    if len(shapes) != 1:
        raise ValueError(f"{what}: expected exactly one of {', '.join(_SHAPES)}, got "
                         f"{', '.join(shapes) if shapes else 'none'}")
    if "pose" not in entry:
        raise ValueError(f"{what}: no pose (x y z m, roll pitch yaw rad in the scene's frame)")
    T = se3.pose_from_xyz_rpy(_six(entry["pose"], f"{what}: pose"))
    shape, value = shapes[0], entry[shapes[0]]
    if shape == "mesh":
        if not isinstance(value, str) or not value:
            raise ValueError(f"{what}: mesh = {value!r}, expected a built-in object's name or a mesh file")
        if value in BUILTIN_OBJECTS:
            return value, T
        if value.lower().endswith(".toml") or value in BUILTIN_SCENES:
            raise ValueError(f"{what}: mesh = {value!r} is a scene; a scene holds objects, not scenes")
        return (value if os.path.isabs(value) else os.path.join(here, value)), T
    sizes = _numbers(value, 3 if shape == "box" else 2, f"{what}: {shape}",
                     "sides x y z (m)" if shape == "box" else "radius and height (m)")
    if np.any(sizes <= 0.0) or np.any(sizes > _MAX_SIDE):
        raise ValueError(f"{what}: {shape} = {value!r}, expected sizes in metres over 0 and at most {_MAX_SIDE:g}")
    if shape == "box":
        return trimesh.creation.box(extents=sizes), T
    return trimesh.creation.cylinder(radius=sizes[0], height=sizes[1], sections=48), T


def _six(value, what: str) -> np.ndarray:
    return _numbers(value, 6, what, "x y z (m), roll pitch yaw (rad)")


def _numbers(value, n: int, what: str, meaning: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == n and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok or not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
        raise ValueError(f"{what} = {value!r}, expected {n} finite numbers: {meaning}")
    return np.asarray(value, dtype=np.float64)
