"""What a 3D panel draws, in Foxglove's well-known schemas (foxglove_schemas_protobuf): the cell's
environment and the arm's links as meshes (SceneUpdate), the links' poses (FrameTransforms), the
simulated truth's frame, the contact events at the estimate coloured by residual (PointCloud),
the candidate touches the planner weighed (PointCloud) and the planned touch (SceneUpdate).
`selfcal view` draws the same run in Rerun (replay/view.py).

Frames: `world` (the object's mesh frame) -> `base_estimate` (estimator/tf) -> each link (robot/links,
named as in the URDF); `world` -> `base_truth` (run/truth, in simulation). The arm is drawn where
the estimate puts it: a wrong estimate shows as a hand that touches the table in the air."""

from __future__ import annotations

import io

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.ModelPrimitive_pb2 import ModelPrimitive
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from selfcal_core import se3

from . import codec

__all__ = ["BASE_FRAME", "CANDIDATE_STATES", "LINKS_PERIOD", "ContactHistory", "candidate_cloud", "link_transforms",
           "plan_scene", "run_scene", "truth_transform"]

BASE_FRAME = codec.BASE_FRAME
LINKS_PERIOD = 0.1  # s of robot time between two robot/links messages (10 Hz)
# the links' poses are drawn at 2^-16 m and 2^-16 (15 um, 15 urad): binary fractions leave the
# doubles' low bytes zero, and a recording keeps 10 Hz of links in ~80 kB a minute instead of 230
_LINK_GRID = 2.0 ** 16

ENVIRONMENT_RGBA = (0.62, 0.47, 0.33, 1.0)
ARM_RGBA = (0.82, 0.82, 0.86, 1.0)
PLAN_RGBA = (0.15, 0.55, 0.95, 1.0)


def _color(rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _set_pose(pose, T: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in T[3:])


def _model(mesh, rgba) -> ModelPrimitive:
    """A mesh as a glTF binary inside the message (a layout needs no files beside the recording)."""
    buf = io.BytesIO()
    mesh.export(buf, file_type="glb")
    m = ModelPrimitive(media_type="model/gltf-binary", data=buf.getvalue(), override_color=True, color=_color(rgba))
    m.scale.x = m.scale.y = m.scale.z = 1.0
    _set_pose(m.pose, se3.IDENTITY)
    return m


def _x_onto(v: np.ndarray) -> np.ndarray:
    """A quaternion (xyzw) turning +x onto the unit vector v."""
    x = np.array([1.0, 0.0, 0.0])
    axis, c = np.cross(x, v), float(np.dot(x, v))
    s = float(np.linalg.norm(axis))
    if s < 1e-9:  # along x already, or against it (half a turn about z)
        return se3.IDENTITY[3:].copy() if c > 0 else np.array([0.0, 0.0, 1.0, 0.0])
    return se3.so3_exp(axis / s * np.arctan2(s, c))


def run_scene(env, robot, t: float) -> SceneUpdate:
    """The run's fixed geometry, sent once: the environment in `world`, each link's mesh in its
    own frame (frame_locked: it follows robot/links)."""
    out = SceneUpdate()
    ent = out.entities.add(id="environment", frame_id="world")
    codec.stamp(ent.timestamp, t)
    ent.models.append(_model(env.mesh, ENVIRONMENT_RGBA))
    for _, name, mesh in robot.link_meshes:
        ent = out.entities.add(id=f"arm/{name}", frame_id=name, frame_locked=True)
        codec.stamp(ent.timestamp, t)
        ent.models.append(_model(mesh, ARM_RGBA))
    return out


def link_transforms(robot, q: np.ndarray, t: float) -> FrameTransforms:
    """base_estimate -> each link at joint angles q (nq,), rad."""
    poses = np.round(robot.link_poses(q) * _LINK_GRID) / _LINK_GRID
    return FrameTransforms(transforms=[codec.transform(BASE_FRAME, name, T, t) for (_, name, _), T in zip(robot.link_meshes, poses)])


def truth_transform(T_world_base_true: np.ndarray, t: float) -> FrameTransform:
    return codec.transform("world", "base_truth", T_world_base_true, t)


class ContactHistory:
    """Every event of the run so far, for estimator/contacts: `add(action, T_base_ee, contact)`
    per action, `cloud(distance_model, T_world_base, t)` draws them all at the estimate: each
    hand tip in the world with its residual (the hand's distance to the object, m; 0 where not in
    contact), whether in contact and its action, as fields Foxglove can colour by."""

    def __init__(self, tip_ee: np.ndarray):
        self.tip_ee = np.asarray(tip_ee, dtype=np.float64)
        self.T_base_ee, self.contact, self.action = np.zeros((0, 7)), np.zeros(0, np.int32), np.zeros(0, np.int32)

    def add(self, action: int, T_base_ee: np.ndarray, contact: np.ndarray) -> None:
        self.T_base_ee = np.concatenate([self.T_base_ee, np.asarray(T_base_ee, dtype=np.float64).reshape(-1, 7)])
        self.contact = np.concatenate([self.contact, np.asarray(contact, dtype=np.int32)])
        self.action = np.concatenate([self.action, np.full(len(contact), action, dtype=np.int32)])

    def cloud(self, distance_model, T_world_base: np.ndarray, t: float) -> PointCloud:
        T = np.asarray(T_world_base, dtype=np.float64)
        tips = se3.transform_points(T, se3.transform_points(self.T_base_ee, self.tip_ee)) if len(self.contact) \
            else np.zeros((0, 3))
        residual = np.zeros(len(self.contact))
        touching = self.contact == 1
        if touching.any():
            residual[touching] = distance_model.distances(T, self.T_base_ee[touching])[0]
        return codec.point_cloud(tips, {"residual_mm": 1e3 * residual, "contact": self.contact,
                                        "action": self.action}, t)


# planner/candidates' `state` field: not weighed (out of reach, or excluded under this estimate),
# weighed, planned but infeasible, chosen, planned and feasible but not chosen
CANDIDATE_STATES = ("excluded", "weighed", "infeasible", "chosen", "feasible")


def candidate_cloud(r_world: np.ndarray, choice, t: float) -> PointCloud:
    """Every candidate touch (r_world (D, 3) m, the object's fixed candidates) as the planner saw
    it for one action (calibrate.Choice): `score` its expected variance reduction (0 without
    one), `state` an index into CANDIDATE_STATES, and the `action`."""
    state = choice.allowed.astype(np.int32)
    state[choice.planned] = 2
    state[choice.feasible] = 4
    if choice.chosen is not None:
        state[choice.chosen] = 3
    score = np.zeros(len(r_world)) if choice.score is None else choice.score
    return codec.point_cloud(r_world, {"score": score, "state": state, "action": np.full(len(r_world), choice.action)}, t)


def plan_scene(command, T_world_base_plan: np.ndarray, t: float) -> SceneUpdate:
    """The action's planned touch in the world at the estimate it was planned from: an arrow
    onto the reference contact against n, the slide as a line from it."""
    T = np.asarray(T_world_base_plan, dtype=np.float64)
    r = se3.transform_points(T, np.asarray(command.r_base))
    n = se3.quat_rotate(T[3:], np.asarray(command.n_base))
    d = se3.quat_rotate(T[3:], np.asarray(command.slide_base))
    out = SceneUpdate()
    ent = out.entities.add(id="plan", frame_id="world")
    codec.stamp(ent.timestamp, t)
    start = r + command.standoff * n
    # the arrow's +x points from the standoff onto r
    arrow = ArrowPrimitive(shaft_length=0.8 * command.standoff, shaft_diameter=0.006,
                           head_length=0.2 * command.standoff, head_diameter=0.015, color=_color(PLAN_RGBA))
    _set_pose(arrow.pose, np.concatenate([start, _x_onto(-n)]))
    ent.arrows.append(arrow)
    line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.004, color=_color(PLAN_RGBA))
    _set_pose(line.pose, se3.IDENTITY)
    for p in (r, r + command.max_slide * d):
        line.points.add(x=float(p[0]), y=float(p[1]), z=float(p[2]))
    ent.lines.append(line)
    return out
