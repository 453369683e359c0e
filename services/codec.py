"""Conversions between selfcal_core's types and the wire messages, one pair per type. The only
place that knows both sides, so that services and replay decode alike."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

from selfcal_core.actions import SlideCommand
from selfcal_core.contact import RobotState
from selfcal_core.convergence import Verdict
from selfcal_core.kinematic_sim import ContactEvents

from .proto import selfcal_v1_pb2 as pb

__all__ = [
    "decode_command", "decode_events", "decode_pose", "decode_state", "decode_verdict",
    "encode_command", "encode_events", "encode_pose", "encode_state", "encode_verdict",
    "frame_transform", "particle_cloud", "stamp",
]


def stamp(msg_field, t: float) -> None:
    """Set a google.protobuf.Timestamp field from seconds."""
    ns = int(round(t * 1e9))  # rounding the fraction alone would turn 2.9999999999 into 2.0
    msg_field.seconds, msg_field.nanos = divmod(ns, 1_000_000_000)


def encode_pose(T: np.ndarray) -> pb.Pose:
    T = np.asarray(T, dtype=np.float64)
    return pb.Pose(x=T[0], y=T[1], z=T[2], qx=T[3], qy=T[4], qz=T[5], qw=T[6])


def decode_pose(p: pb.Pose) -> np.ndarray:
    return np.array([p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw])


def _vec(values, n: int, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if len(a) != n:
        raise ValueError(f"{what}: expected {n} values, got {len(a)}")
    return a


def encode_state(s: RobotState, seq: int, action: int, phase: str) -> pb.RobotState:
    m = pb.RobotState(seq=seq, action=action, phase=phase, q=s.q, dq=s.dq, tau=s.tau, wrench_ee=s.wrench_ee)
    stamp(m.stamp, s.stamp)
    return m


def decode_state(m: pb.RobotState, nq: int) -> RobotState:
    return RobotState(m.stamp.seconds + 1e-9 * m.stamp.nanos, _vec(m.q, nq, "RobotState.q"),
                      _vec(m.dq, nq, "RobotState.dq"), _vec(m.tau, nq, "RobotState.tau"),
                      _vec(m.wrench_ee, 6, "RobotState.wrench_ee"))


def encode_command(c: SlideCommand, candidate: int = 0) -> pb.SlideCommand:
    return pb.SlideCommand(action=c.action, r_base=c.r_base, n_base=c.n_base, slide_base=c.slide_base,
                           quat_base_ee=c.quat_base_ee, standoff=c.standoff, overshoot=c.overshoot,
                           max_slide=c.max_slide, event_spacing=c.event_spacing,
                           q_start=[] if c.q_start is None else c.q_start, candidate=candidate,
                           slow_distance=c.slow_distance,
                           via_base=[] if c.via_base is None else np.asarray(c.via_base).ravel(),
                           lead_ee=[] if c.lead_ee is None else c.lead_ee)


def decode_command(m: pb.SlideCommand) -> SlideCommand:
    n = _vec(m.n_base, 3, "SlideCommand.n_base")
    if abs(np.linalg.norm(n) - 1.0) > 1e-3:
        raise ValueError(f"SlideCommand.n_base {n.tolist()}: expected a unit vector")
    q_start = np.asarray(m.q_start, dtype=np.float64) if len(m.q_start) else None
    via = None
    if len(m.via_base):
        if len(m.via_base) % 7:
            raise ValueError(f"SlideCommand.via_base has {len(m.via_base)} numbers: expected poses of 7")
        via = np.asarray(m.via_base, dtype=np.float64).reshape(-1, 7)
    for name in ("standoff", "overshoot", "max_slide", "event_spacing", "slow_distance"):
        if not getattr(m, name) > 0:
            raise ValueError(f"SlideCommand.{name} = {getattr(m, name)!r}: expected > 0 m")
    return SlideCommand(m.action, _vec(m.r_base, 3, "SlideCommand.r_base"), n,
                        _vec(m.slide_base, 3, "SlideCommand.slide_base"),
                        _vec(m.quat_base_ee, 4, "SlideCommand.quat_base_ee"), m.standoff, m.overshoot, m.max_slide,
                        m.event_spacing, q_start, m.slow_distance, via,
                        _vec(m.lead_ee, 3, "SlideCommand.lead_ee") if len(m.lead_ee) else None)


def encode_events(e: ContactEvents) -> pb.ContactEvents:
    return pb.ContactEvents(action=e.action, status=e.status, events=[
        pb.ContactEvents.Event(q=q, contact=bool(c)) for q, c in zip(e.q, e.contact)])


def decode_events(m: pb.ContactEvents, nq: int) -> ContactEvents:
    q = np.stack([_vec(ev.q, nq, f"ContactEvents.events[{j}].q") for j, ev in enumerate(m.events)]) if m.events \
        else np.zeros((0, nq))
    return ContactEvents(m.action, q, np.array([int(ev.contact) for ev in m.events], dtype=np.int32), m.status)


def encode_verdict(action: int, v: Verdict) -> pb.Verdict:
    return pb.Verdict(action=action, confident=v.confident, stable=v.stable, consistent=v.consistent,
                      consecutive=v.consecutive, sigma_scale=v.sigma_scale, terminate=v.terminate, std=v.std)


def decode_verdict(m: pb.Verdict) -> Verdict:
    return Verdict(m.action, m.confident, m.stable, m.consistent, m.consecutive, m.sigma_scale, m.terminate,
                   _vec(m.std, 6, "Verdict.std"))


def frame_transform(T_world_base: np.ndarray, t: float) -> FrameTransform:
    """The estimate as a Foxglove transform world -> base."""
    T = np.asarray(T_world_base, dtype=np.float64)
    m = FrameTransform(parent_frame_id="world", child_frame_id="base_estimate")
    stamp(m.timestamp, t)
    m.translation.x, m.translation.y, m.translation.z = T[:3]
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = T[3:]
    return m


def particle_cloud(positions_world: np.ndarray, weights: np.ndarray, t: float) -> PointCloud:
    """Particle base positions (K, 3) m and their weights (K,) as a Foxglove point cloud."""
    pts = np.concatenate([np.asarray(positions_world, np.float32), np.asarray(weights, np.float32)[:, None]], axis=1)
    m = PointCloud(frame_id="world", point_stride=16, data=np.ascontiguousarray(pts).tobytes(), fields=[
        PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
        for i, n in enumerate(("x", "y", "z", "weight"))])
    stamp(m.timestamp, t)
    m.pose.orientation.w = 1.0
    return m
