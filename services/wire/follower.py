"""The launcher's view of a run: one ActionRecord per action from the messages of the three
services that make it (the contact service's events, the estimator's Estimate, the verifier's
Verdict), which may arrive in any order -- `selfcal_core.calibrate.make_record`, as an in-process
run makes it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from selfcal_core.calibrate import make_record
from selfcal_core.types import ActionRecord, Outcome

from . import codec
from .proto import selfcal_v1_pb2 as pb

__all__ = ["ActionMessages", "RunFollower"]


@dataclass
class ActionMessages:
    """One action's messages, once all are in (command: None if it was not seen)."""

    record: ActionRecord
    command: pb.SlideCommand | None
    events: pb.ContactEvents
    estimate: pb.Estimate
    verdict: pb.Verdict


class RunFollower:
    """`on(topic, msg, now)` for driver/command, contact/events, estimator/estimate and
    verifier/verdict (now: a monotonic time, s); returns the action's ActionMessages when its
    last message arrives, else None. `records` holds the ActionRecords in completion order.
    robot: a RobotModel, for the events' Gamma(q_j) in the records (what the result's quality
    is assessed from); without it the records carry none."""

    KINDS = ("contact/events", "estimator/estimate", "verifier/verdict")

    def __init__(self, T_world_base_true: np.ndarray | None = None, robot=None):
        self.T_world_base_true, self.robot = T_world_base_true, robot
        self.records: list[ActionRecord] = []
        self._parts: dict[str, dict[int, object]] = {k: {} for k in ("driver/command", *self.KINDS)}
        self._t_command: dict[int, float] = {}

    def on(self, topic: str, msg, now: float) -> ActionMessages | None:
        k = msg.action
        self._parts[topic][k] = msg
        if topic == "driver/command":
            self._t_command[k] = now
            return None
        if not all(k in self._parts[kind] for kind in self.KINDS):
            return None
        ev, est, vm = (self._parts[kind].pop(k) for kind in self.KINDS)
        cmd = self._parts["driver/command"].pop(k, None)
        contact = np.array([e.contact for e in ev.events], dtype=np.int32)
        G = None
        if self.robot is not None:
            G = self.robot.fk(np.array([e.q for e in ev.events], dtype=np.float64)) if ev.events else np.zeros((0, 7))
        covariance = np.asarray(est.covariance).reshape(6, 6) if len(est.covariance) == 36 else None
        rec = make_record(k, cmd.candidate if cmd else -1, Outcome.parse(ev.status), contact,
                          codec.best_pose(est), est.ess, est.stages, codec.decode_verdict(vm),
                          now - self._t_command.pop(k, now), self.T_world_base_true, G, covariance)
        self.records.append(rec)
        return ActionMessages(rec, cmd, ev, est, vm)
