"""Conversions between selfcal_core's types and the wire messages, one pair per type. The only
place that knows both sides, so that services and replay decode alike. Each decode checks the
lengths it needs and raises ValueError naming the field."""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

from selfcal_core.calibrate import Update
from selfcal_core.config import CalibrationConfig
from selfcal_core.particle_filter import StepResult
from selfcal_core.types import STATE_QUANTA, TRANSIT_BACKOFF, ContactEvents, Outcome, OutcomeKind, RobotState, SlideCommand, Verdict

from .proto import selfcal_v1_pb2 as pb

__all__ = [
    "BASE_FRAME", "CLOUD_POINTS", "action_end", "action_stats", "checked_pose", "cloud_fields", "cloud_message",
    "decode_command", "decode_events", "decode_point_cloud", "decode_pose", "decode_states", "decode_update",
    "decode_validation", "decode_verdict", "drawn_poses", "encode_check", "encode_command", "encode_events",
    "encode_pose", "encode_states", "encode_update", "encode_verdict", "frame_transform", "particle_cloud",
    "point_cloud", "stamp", "transform",
]

CLOUD_POINTS = 2000  # particles sent to viewers per update
BASE_FRAME = "base_estimate"  # the estimated base's frame (estimator/tf's child)
MAX_BATCH = 10_000  # samples a RobotStateBatch may hold (10 s at 1 kHz): a larger count is a corrupt one
_STATE_FIELDS = ("q", "dq", "tau", "wrench_ee")


def stamp(msg_field, t: float) -> None:
    """Set a google.protobuf.Timestamp field from seconds."""
    ns = int(round(t * 1e9))  # rounding the fraction alone would turn 2.9999999999 into 2.0
    msg_field.seconds, msg_field.nanos = divmod(ns, 1_000_000_000)


def encode_pose(T: np.ndarray) -> pb.Pose:
    T = np.asarray(T, dtype=np.float64)
    return pb.Pose(x=T[0], y=T[1], z=T[2], qx=T[3], qy=T[4], qz=T[5], qw=T[6])


def decode_pose(p: pb.Pose) -> np.ndarray:
    return np.array([p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw])


def checked_pose(p: pb.Pose, what: str) -> np.ndarray:
    """decode_pose of a pose that must be one: finite, its quaternion of unit length."""
    T = decode_pose(p)
    if not np.all(np.isfinite(T)) or abs(float(np.linalg.norm(T[3:])) - 1.0) > 1e-6:
        raise ValueError(f"{what} {T.tolist()}: expected a finite pose with a unit quaternion")
    return T


def _vec(values, n: int, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if len(a) != n:
        raise ValueError(f"{what}: expected {n} values, got {len(a)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: expected finite values, got {a.tolist()}")
    return a


def encode_states(samples: list[RobotState], seq: int, action: int, phase: str) -> pb.RobotStateBatch:
    """Consecutive samples of one action and phase, taken at STATE_QUANTA (quantize_state)."""
    m = pb.RobotStateBatch(seq=seq, action=action, phase=phase, count=len(samples))
    columns = {"stamp_ns": np.array([[s.stamp] for s in samples]) / STATE_QUANTA["stamp"]}
    for f in _STATE_FIELDS:
        columns[f] = np.array([getattr(s, f) for s in samples], dtype=np.float64) / np.asarray(STATE_QUANTA[f])
    for f, x in columns.items():
        steps = np.diff(np.round(x).astype(np.int64), axis=0, prepend=0)  # (count, k), the first absolute
        getattr(m, f).extend(steps.T.ravel().tolist())
    return m


def decode_states(m: pb.RobotStateBatch, nq: int) -> list[RobotState]:
    """The batch's samples, bit for bit those the driver quantized."""
    n = m.count
    if not 1 <= n <= MAX_BATCH:
        raise ValueError(f"RobotStateBatch.count {n}: expected 1 to {MAX_BATCH} samples")
    columns = {}
    for f, k in (("stamp_ns", 1), ("q", nq), ("dq", nq), ("tau", nq), ("wrench_ee", 6)):
        steps = getattr(m, f)
        if len(steps) != k * n:
            raise ValueError(f"RobotStateBatch.{f}: expected {k} x {n} values, got {len(steps)}")
        columns[f] = np.cumsum(np.asarray(steps, dtype=np.int64).reshape(k, n), axis=1).T
    t = columns["stamp_ns"][:, 0] * STATE_QUANTA["stamp"]
    values = [columns[f] * np.asarray(STATE_QUANTA[f]) for f in _STATE_FIELDS]
    return [RobotState(float(t[i]), *(v[i] for v in values)) for i in range(n)]


def action_end(action: int, outcome, samples: int, stats: dict) -> pb.ActionStatus:
    """The driver's last word on an action: DONE (REFUSED when it never moved) with its outcome,
    the robot samples it streamed, and the driver's `stats()` so far (peak forces, robot time in
    all and by phase)."""
    state = pb.ActionStatus.REFUSED if outcome.kind is OutcomeKind.REFUSED else pb.ActionStatus.DONE
    return pb.ActionStatus(action=action, state=state, reason=str(outcome), samples=samples,
                           max_contact_force_n=stats.get("max_contact_force_n", 0.0),
                           max_true_contact_force_n=stats.get("max_true_contact_force_n", 0.0),
                           sim_time_s=stats.get("sim_time_s", 0.0),
                           robot_time_by_phase_s=stats.get("robot_time_by_phase_s", {}))


def action_stats(m: pb.ActionStatus) -> dict:
    """What action_end carried of the driver's `stats()`, by the same keys."""
    return {"max_contact_force_n": m.max_contact_force_n, "max_true_contact_force_n": m.max_true_contact_force_n,
            "sim_time_s": m.sim_time_s, "robot_time_by_phase_s": dict(m.robot_time_by_phase_s)}


def encode_command(c: SlideCommand, candidate: int = 0) -> pb.SlideCommand:
    return pb.SlideCommand(action=c.action, r_base=c.r_base, n_base=c.n_base, slide_base=c.slide_base,
                           quat_base_ee=c.quat_base_ee, standoff=c.standoff, overshoot=c.overshoot,
                           max_slide=c.max_slide, event_spacing=c.event_spacing,
                           q_start=[] if c.q_start is None else c.q_start, candidate=candidate,
                           slow_distance=c.slow_distance,
                           via_base=[] if c.via_base is None else np.asarray(c.via_base).ravel(),
                           lead_ee=[] if c.lead_ee is None else c.lead_ee, validation=c.validation,
                           hop_from=c.hop_from, hop_via_base=[] if c.hop_via_base is None else np.ravel(c.hop_via_base),
                           hop_slow_distance=c.hop_slow_distance, slow_slide=c.slow_slide)


def _poses(values, name: str) -> np.ndarray | None:
    """(K, 7) poses of a repeated field, None where it is empty."""
    if not len(values):
        return None
    if len(values) % 7:
        raise ValueError(f"SlideCommand.{name} has {len(values)} numbers: expected poses of 7")
    return np.asarray(values, dtype=np.float64).reshape(-1, 7)


def decode_command(m: pb.SlideCommand) -> SlideCommand:
    """The command, checked (`SlideCommand.check`): a driver executes what this returns."""
    n = _vec(m.n_base, 3, "SlideCommand.n_base")
    q_start = np.asarray(m.q_start, dtype=np.float64) if len(m.q_start) else None
    via, hop_via = (_poses(m.via_base, "via_base"), _poses(m.hop_via_base, "hop_via_base"))
    cmd = SlideCommand(m.action, _vec(m.r_base, 3, "SlideCommand.r_base"), n,
                       _vec(m.slide_base, 3, "SlideCommand.slide_base"),
                       _vec(m.quat_base_ee, 4, "SlideCommand.quat_base_ee"), m.standoff, m.overshoot, m.max_slide,
                       m.event_spacing, q_start, m.slow_distance, via,
                       _vec(m.lead_ee, 3, "SlideCommand.lead_ee") if len(m.lead_ee) else None, m.validation,
                       m.hop_from, hop_via, m.hop_slow_distance if m.hop_from else TRANSIT_BACKOFF, m.slow_slide)
    cmd.check()
    return cmd


def encode_events(e: ContactEvents, validation: bool = False) -> pb.ContactEvents:
    return pb.ContactEvents(action=e.action, status=str(e.outcome), validation=validation, events=[
        pb.ContactEvents.Event(q=q, contact=bool(c)) for q, c in zip(e.q, e.contact)])


def encode_check(c) -> pb.ValidationCheck:
    """A validate.Check as its message."""
    return pb.ValidationCheck(action=c.action, r_world=c.r_world, outcome=c.outcome, touched=c.error is not None,
                              error_m=c.error or 0.0, contacts=c.contacts, candidate=c.candidate,
                              T_base_ee=[] if c.T_base_ee is None else c.T_base_ee)


def encode_validation(res: pb.RunResult, v) -> None:
    """A validate.Validation into its RunResult's fields."""
    res.validation_tolerance, res.validation_planned = v.tolerance, v.planned
    res.checks.extend(encode_check(c) for c in v.checks)
    res.earlier_checks.extend(encode_check(c) for c in v.earlier)


def decode_validation(res: pb.RunResult):
    """The validate.Validation of a RunResult, or None when it had no validation touches."""
    from selfcal_core.validate import Check, Validation

    if not res.validation_planned and not res.earlier_checks:
        return None

    def checks(ms):
        return [Check(c.action, _vec(c.r_world, 3, "ValidationCheck.r_world"), c.outcome,
                      c.error_m if c.touched else None, c.contacts, c.candidate,
                      _vec(c.T_base_ee, 7, "ValidationCheck.T_base_ee") if len(c.T_base_ee) else None)
                for c in ms]

    return Validation(checks(res.checks), res.validation_tolerance, res.validation_planned, checks(res.earlier_checks))


def decode_events(m: pb.ContactEvents, nq: int) -> ContactEvents:
    q = np.stack([_vec(ev.q, nq, f"ContactEvents.events[{j}].q") for j, ev in enumerate(m.events)]) if m.events \
        else np.zeros((0, nq))
    return ContactEvents(m.action, q, np.array([int(ev.contact) for ev in m.events], dtype=np.int32),
                         Outcome.parse(m.status))


def encode_update(u: Update, config: CalibrationConfig) -> pb.Estimate:
    """The Estimate of one filter update (the estimator service's, in-process runs' and replay's)."""
    f, res = config.filter, u.result
    m = pb.Estimate(action=u.action, T_world_base=encode_pose(res.estimate), variance=res.variance,
                    covariance=res.covariance.ravel(), sigma_trans=f.sigma_trans0 * u.sigma_scale,
                    sigma_rot=f.sigma_rot0 * u.sigma_scale, particles=f.particles, ess=res.ess, stages=res.stages,
                    consistency_distance=u.consistency_distance,
                    consistency_contact=np.asarray(u.consistency_contact).astype(bool),
                    update_time_s=u.update_time_s, drawn=[encode_pose(T) for T in u.drawn])
    if u.refined is not None:
        m.refined.CopyFrom(encode_pose(u.refined))
        m.information_std.extend(u.information_std)
    return m


def decode_update(m: pb.Estimate, config: CalibrationConfig) -> Update:
    """The filter update an Estimate reports, as the verifier judges it."""
    cov = _vec(m.covariance, 36, "Estimate.covariance")
    d = _vec(m.consistency_distance, len(m.consistency_distance), "Estimate.consistency_distance")
    c = np.asarray(m.consistency_contact, dtype=np.int32)
    if len(d) != len(c):
        raise ValueError(f"Estimate.consistency_distance has {len(d)} values, consistency_contact {len(c)}")
    if not (np.isfinite(m.ess) and m.ess >= 0 and m.stages >= 1):
        raise ValueError(f"Estimate.ess = {m.ess!r}, stages = {m.stages}: expected ess >= 0 and stages >= 1")
    res = StepResult(checked_pose(m.T_world_base, "Estimate.T_world_base"), cov.reshape(6, 6), m.ess, 0.0, m.stages)
    refined, std = None, None
    if m.HasField("refined"):
        refined = checked_pose(m.refined, "Estimate.refined")
        std = _vec(m.information_std, 6, "Estimate.information_std")
        if np.any(std < 0):
            raise ValueError(f"Estimate.information_std = {std.tolist()}: expected 1-sigmas >= 0")
    elif len(m.information_std):
        raise ValueError("Estimate.information_std without Estimate.refined: expected both or neither")
    return Update(m.action, res, d, c, m.sigma_trans / config.filter.sigma_trans0, m.update_time_s, drawn_poses(m),
                  refined, std)


def best_pose(m: pb.Estimate) -> np.ndarray:
    """(7,) the pose an Estimate says to act on and report (Update.best): its refined estimate
    where it has one, else the particles' mean; checked."""
    if m.HasField("refined"):
        return checked_pose(m.refined, "Estimate.refined")
    return checked_pose(m.T_world_base, "Estimate.T_world_base")


def drawn_poses(m: pb.Estimate) -> np.ndarray:
    """(K, 7) the poses an Estimate's `drawn` holds, each checked."""
    return np.array([checked_pose(p, f"Estimate.drawn[{i}]") for i, p in enumerate(m.drawn)]).reshape(-1, 7)


def encode_verdict(action: int, v: Verdict) -> pb.Verdict:
    return pb.Verdict(action=action, confident=v.confident, stable=v.stable, consistent=v.consistent,
                      consecutive=v.consecutive, sigma_scale=v.sigma_scale, terminate=v.terminate, std=v.std)


def decode_verdict(m: pb.Verdict) -> Verdict:
    return Verdict(m.action, m.confident, m.stable, m.consistent, m.consecutive, m.sigma_scale, m.terminate,
                   _vec(m.std, 6, "Verdict.std"))


def transform(parent: str, child: str, T: np.ndarray, t: float) -> FrameTransform:
    """A pose T (7,) of `child` in `parent` as a Foxglove transform."""
    T = np.asarray(T, dtype=np.float64)
    m = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    stamp(m.timestamp, t)
    m.translation.x, m.translation.y, m.translation.z = (float(v) for v in T[:3])
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = (float(v) for v in T[3:])
    return m


def frame_transform(T_world_base: np.ndarray, t: float) -> FrameTransform:
    """The estimate as a Foxglove transform world -> base."""
    return transform("world", BASE_FRAME, T_world_base, t)


def point_cloud(positions_world: np.ndarray, fields: dict[str, np.ndarray], t: float) -> PointCloud:
    """Points (K, 3) m in the world with float32 fields of their own (name -> (K,)), as a
    Foxglove point cloud."""
    names = ("x", "y", "z", *fields)
    pts = np.concatenate([np.asarray(positions_world, np.float32).reshape(-1, 3),
                          *(np.asarray(v, np.float32).reshape(-1, 1) for v in fields.values())], axis=1)
    m = PointCloud(frame_id="world", point_stride=4 * len(names), data=np.ascontiguousarray(pts).tobytes(), fields=[
        PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32) for i, n in enumerate(names)])
    stamp(m.timestamp, t)
    m.pose.position.SetInParent()  # at the origin, but present: Rerun's importer needs both halves
    m.pose.orientation.w = 1.0
    return m


def particle_cloud(positions_world: np.ndarray, weights: np.ndarray, t: float) -> PointCloud:
    """Particle base positions (K, 3) m and their weights (K,) as a Foxglove point cloud."""
    return point_cloud(positions_world, {"weight": weights}, t)


def cloud_fields(msg: PointCloud) -> dict[str, np.ndarray]:
    """The float32 fields of a Foxglove PointCloud, each (K,) float64, by name."""
    names = {f.name: f.offset for f in msg.fields if f.type == PackedElementField.FLOAT32}
    if msg.point_stride < 4 * len(names) or any(o + 4 > msg.point_stride for o in names.values()) or \
            len(msg.data) % max(msg.point_stride, 1):
        raise ValueError(f"PointCloud: fields {sorted(names)} do not fit its stride {msg.point_stride}")
    raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(-1, msg.point_stride)
    return {n: raw[:, o:o + 4].copy().view(np.float32)[:, 0].astype(np.float64) for n, o in names.items()}


def decode_point_cloud(msg: PointCloud) -> np.ndarray:
    """(K, 3) float64 positions of a Foxglove PointCloud with float32 x, y, z fields."""
    fields = cloud_fields(msg)
    if not {"x", "y", "z"} <= set(fields):
        raise ValueError(f"PointCloud: expected float32 x, y, z fields, got {sorted(fields)}")
    return np.stack([fields[a] for a in "xyz"], axis=1)


def cloud_message(particles: np.ndarray, rng: np.random.Generator, t: float) -> PointCloud:
    """A decimated particle cloud (CLOUD_POINTS base positions of the (M, 7) particles) for
    viewers; `rng` decides which."""
    pick = rng.choice(len(particles), size=min(CLOUD_POINTS, len(particles)), replace=False)
    return particle_cloud(particles[pick, :3], np.full(len(pick), 1.0 / len(particles)), t)
