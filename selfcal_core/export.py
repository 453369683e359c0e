"""A calibration written for the tools it goes into: a URDF fixed joint, YAML, the ROS 2
static transform publisher (command and launch snippet), JSON with the 4x4 matrix.

The transform is T_parent_child = T_world_base: the robot's root link (child) in the frame of
the object it was calibrated against (parent). Angles in files are radians; URDF's rpy is
fixed-axis roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), as se3.quat_from_rpy. Floats are
written with 17 significant digits so that reading them back gives the pose to 1e-15."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from . import se3

__all__ = ["FORMATS", "Calibration", "calibration_from_result", "export"]

FORMATS = ("urdf", "yaml", "ros2-tf", "json")


def _f(x: float) -> str:
    return f"{float(x):.17g}"


@dataclass(frozen=True)
class Calibration:
    T_parent_child: np.ndarray  # (7,) xyz (m), quat xyzw
    parent: str
    child: str
    covariance: np.ndarray | None = None  # (6, 6) of (x y z roll pitch yaw) in the child frame, m and rad
    source: str = ""  # where it came from, for the files' header
    caveats: tuple[str, ...] = ()  # why it may not be fit to use (not converged, quality warnings)

    def __post_init__(self):
        T = np.asarray(self.T_parent_child, dtype=np.float64)
        if T.shape != (7,) or not np.all(np.isfinite(T)) or abs(np.linalg.norm(T[3:]) - 1.0) > 1e-6:
            raise ValueError(f"T_parent_child must be xyz and a unit quaternion xyzw, got {T!r}")
        for what, name in (("parent", self.parent), ("child", self.child)):
            if not name or any(c.isspace() or c in "<>\"'&" for c in name):
                raise ValueError(f"{what} frame name {name!r}: expected a non-empty name without spaces or quotes")

    @property
    def rpy(self) -> np.ndarray:
        return se3.rpy_from_quat(self.T_parent_child[3:])

    @property
    def matrix(self) -> np.ndarray:
        return se3.as_matrix(self.T_parent_child)


def calibration_from_result(result: dict, parent: str, child: str, source: str = "") -> Calibration:
    """The Calibration in a result.json; ValueError naming what is missing."""
    try:
        est = result["estimate"]
        T = se3.pose(est["xyz"], est["quat_xyzw"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{source or 'result'}: no estimate with xyz and quat_xyzw ({exc!r})") from None
    caveats = []
    if not result.get("converged", False):
        caveats.append(f"the run did not converge (stop reason: {result.get('stop_reason')})")
    caveats += result.get("quality", {}).get("warnings", [])
    cov = result.get("covariance")
    return Calibration(T, parent, child, None if cov is None else np.asarray(cov, dtype=np.float64), source,
                       tuple(caveats))


def _header(c: Calibration, comment: str) -> list[str]:
    lines = [f"selfcal calibration: T_{c.parent}_{c.child}" + (f" from {c.source}" if c.source else "")]
    lines += [f"CAUTION: {w}" for w in c.caveats]
    return [f"{comment} {line}" for line in lines]


def _urdf(c: Calibration) -> str:
    x, y, z = (_f(v) for v in c.T_parent_child[:3])
    r, p, w = (_f(v) for v in c.rpy)
    head = "\n".join(f"<!-- {h[2:]} -->" for h in _header(c, "#"))
    return (f"{head}\n<!-- rpy: URDF's fixed-axis roll, pitch, yaw about {c.parent}'s x, y, z (rad) -->\n"
            f'<link name="{c.parent}"/>\n'
            f'<joint name="{c.parent}_to_{c.child}" type="fixed">\n'
            f'  <parent link="{c.parent}"/>\n'
            f'  <child link="{c.child}"/>\n'
            f'  <origin xyz="{x} {y} {z}" rpy="{r} {p} {w}"/>\n'
            f"</joint>\n")


def _yaml(c: Calibration) -> str:
    t, q, rpy = c.T_parent_child[:3], c.T_parent_child[3:], c.rpy
    lines = [*_header(c, "#"),
             f"parent_frame: {c.parent}",
             f"child_frame: {c.child}",
             "translation: {" + ", ".join(f"{k}: {_f(v)}" for k, v in zip("xyz", t)) + "}  # m",
             "rotation: {" + ", ".join(f"{k}: {_f(v)}" for k, v in zip("xyzw", q)) + "}  # quaternion",
             "rpy: {" + ", ".join(f"{k}: {_f(v)}" for k, v in zip(("roll", "pitch", "yaw"), rpy))
             + "}  # rad, fixed axes (URDF)"]
    if c.covariance is not None:
        lines.append("# of (x, y, z, roll, pitch, yaw) in the child frame, m and rad: T = T_parent_child * delta")
        lines.append("covariance:")
        lines += ["  - [" + ", ".join(_f(v) for v in row) + "]" for row in c.covariance]
    return "\n".join(lines) + "\n"


def _ros2(c: Calibration) -> str:
    t, q = c.T_parent_child[:3], c.T_parent_child[3:]
    args = [*(f"--{k} {_f(v)}" for k, v in zip("xyz", t)), *(f"--q{k} {_f(v)}" for k, v in zip("xyzw", q)),
            f"--frame-id {c.parent}", f"--child-frame-id {c.child}"]
    launch_args = ", ".join(f"'{a.split()[0]}', '{a.split()[1]}'" for a in args)
    return "\n".join([
        *_header(c, "#"),
        "ros2 run tf2_ros static_transform_publisher " + " ".join(args),
        "",
        "# or in a Python launch file:",
        "# from launch_ros.actions import Node",
        f"# Node(package='tf2_ros', executable='static_transform_publisher', name='selfcal_{c.child}',",
        f"#      arguments=[{launch_args}])",
    ]) + "\n"


def _json(c: Calibration) -> str:
    out = {"parent": c.parent, "child": c.child, "xyz": c.T_parent_child[:3].tolist(),
           "quat_xyzw": c.T_parent_child[3:].tolist(), "rpy": c.rpy.tolist(), "matrix": c.matrix.tolist(),
           "covariance": None if c.covariance is None else c.covariance.tolist(), "source": c.source,
           "caveats": list(c.caveats)}
    return json.dumps(out, indent=2) + "\n"


def export(c: Calibration, fmt: str) -> str:
    """The calibration as text in `fmt` (one of FORMATS)."""
    writers = {"urdf": _urdf, "yaml": _yaml, "ros2-tf": _ros2, "json": _json}
    if fmt not in writers:
        raise ValueError(f"export format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return writers[fmt](c)
