"""`selfcal service estimator`: the particle filter. One update per action's ContactEvents, with
the motion noise sigma_t the verifier set after the previous update; publishes the Estimate (and
for viewers the estimated base as a transform, a decimated particle cloud and every event so far
at the estimate). Answers queries
for its latest Estimate (the prior, before the first action)."""

from __future__ import annotations

import logging
import time

import numpy as np

from selfcal_core.calibrate import Estimator, Setup, event_poses

from .wire import codec
from .wire.scene import ContactHistory
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["VERDICT_WAIT", "EstimatorHandler", "run"]

log = logging.getLogger(__name__)

VERDICT_WAIT = 30.0  # s to wait for the previous action's verdict before updating without it
JOINT_LIMIT_SLACK = 0.05  # rad past a joint limit that an encoder may read (noise, calibration)


class EstimatorHandler:
    """The service's state and its reaction to each message, without Zenoh: `on_events` queues
    an action's events, `on_verdict` takes a verdict, and `poll(now)` updates the filter for each
    queued action whose previous verdict is in (or was waited for VERDICT_WAIT s) and returns the
    messages to publish, as (topic, message)."""

    def __init__(self, setup: Setup, T_world_base_guess: np.ndarray, seed: int):
        self.setup = setup
        self.estimator = Estimator(setup, T_world_base_guess, seed)
        self.rng = np.random.default_rng(seed)  # which particles the viewers' cloud shows
        e = self.estimator
        self.latest = pb.Estimate(action=0, T_world_base=codec.encode_pose(e.estimate),
                                  variance=np.diag(e.covariance), covariance=e.covariance.ravel(),
                                  particles=setup.config.filter.particles,
                                  drawn=[codec.encode_pose(T) for T in e.drawn])
        self._pending: list[tuple[float, object]] = []  # (arrival time, ContactEvents)
        self._last_action = 0  # the newest action taken in
        self.contacts = ContactHistory(setup.robot.tip_ee)

    def on_verdict(self, msg: pb.Verdict) -> None:
        self.estimator.take_verdict(msg.action, msg.sigma_scale)

    def on_events(self, msg: pb.ContactEvents, now: float) -> None:
        """Queue an action's events. ValueError (the message is dropped) for events that are not
        the next action's, or whose joint angles lie past the arm's limits: one such event would
        collapse the particles onto a pose no real arm reached."""
        robot = self.setup.robot
        ev = codec.decode_events(msg, robot.nq)
        if ev.action <= self._last_action:
            raise ValueError(f"ContactEvents of action {ev.action}: action {self._last_action} was already taken in")
        outside = (ev.q < robot.q_lower - JOINT_LIMIT_SLACK) | (ev.q > robot.q_upper + JOINT_LIMIT_SLACK)
        if np.any(outside):
            j, i = np.argwhere(outside)[0]
            raise ValueError(f"ContactEvents of action {ev.action}: event {j} has joint {i} at {ev.q[j, i]:.3f} rad, "
                             f"outside its limits [{robot.q_lower[i]:.3f}, {robot.q_upper[i]:.3f}]")
        self._last_action = ev.action
        self._pending.append((now, ev))

    def poll(self, now: float) -> list[tuple[str, object]]:
        out = []
        while self._pending:
            t_arrived, ev = self._pending[0]
            if not self.estimator.has_previous_verdict():
                if now - t_arrived < VERDICT_WAIT:
                    break
                log.warning("estimator: no verdict for action %d; sigma_t stays x%.2f", self.estimator.previous,
                            self.estimator.sigma_scale)
            self._pending.pop(0)
            G = event_poses(self.setup.robot, ev)
            u = self.estimator.update(ev.action, G, ev.contact)
            self.latest = codec.encode_update(u, self.setup.config)
            self.contacts.add(ev.action, G, ev.contact)
            t = time.time()
            out += [("estimator/estimate", self.latest),
                    ("estimator/tf", codec.frame_transform(u.result.estimate, t)),
                    ("estimator/particles", codec.cloud_message(self.estimator.pf.particles_numpy(), self.rng, t)),
                    ("estimator/contacts", self.contacts.cloud(self.setup.model, u.result.estimate, t))]
            log.info("estimator: action %d, %d events, update %.2f s, ESS %.0f", ev.action, ev.count,
                     u.update_time_s, u.result.ess)
        return out


def run(node, spec) -> int:
    handler = EstimatorHandler(spec.setup(), np.array(spec.T_world_base_guess), spec.seed)

    def publish_ready():
        for topic, msg in handler.poll(time.monotonic()):
            node.publish(topic, msg)

    def on_verdict(msg):
        handler.on_verdict(msg)
        publish_ready()

    def on_events(msg):
        handler.on_events(msg, time.monotonic())
        publish_ready()

    node.subscribe("verifier/verdict", on_verdict)
    node.subscribe("contact/events", on_events)
    node.serve("estimator/estimate", lambda: handler.latest)
    node.ready()
    log.info("estimator: %d particles on %s", spec.calibration_config.filter.particles, handler.setup.device)
    node.spin(idle=publish_ready, idle_period=1.0)
    return 0
