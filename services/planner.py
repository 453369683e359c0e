"""`selfcal service planner`: owns the loop of one run. Waits for the other services, then per
action: picks the next reference contact from the latest Estimate (Sec. V-B), sends the
SlideCommand, and waits for the driver's outcome, the Estimate and the Verdict; stops when the
verifier says so, the planner finds nothing feasible, max_actions is reached or a service
dies. After convergence come the validation touches: each waits for its outcome and its events
on contact/checks, which the filter never sees. Publishes RunInfo (and for viewers the scene, the
truth in simulation) at the start, each command drawn in the world with the candidates it was
chosen from, and RunResult at the end."""

from __future__ import annotations

import logging
import time

import numpy as np

from selfcal_core.calibrate import STOP_CONVERGED, STOP_MAX_ACTIONS, Planner, RunControl, Setup
from selfcal_core.drivers import driver_info
from selfcal_core.types import Outcome

from .wire import codec, scene, topics
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["ACTION_TIMEOUT", "LINK_GRACE", "Absences", "START_TIMEOUT", "PlannerHandler", "run"]

log = logging.getLogger(__name__)

START_TIMEOUT = 120.0  # s for the other services to come up (the estimator builds its SDF)
ACTION_TIMEOUT = 900.0  # s of wall time for one action's outcome, estimate and verdict
ACK_TIMEOUT = 5.0  # s for the driver to accept a command before it is sent again
ACK_TRIES = 6  # sends of one command before the run ends for want of a driver
# s a service's liveliness token may be gone before the run ends for it: zenoh closes the link of a
# process quiet for its lease (stalled, swapping, starved) and the token comes back with the link
# (the messages of the gap come back from the publishers' caches: services/node.py)
LINK_GRACE = 10.0


class PlannerHandler:
    """The planner's side of the run, without Zenoh: `start(prior)` and `on_action(status,
    estimate, verdict)` each return the next SlideCommand, or None once the run stops; `stop(reason)`
    ends it from outside (a dead service, a timeout); `result()` is the RunResult."""

    def __init__(self, setup: Setup, run_id: str, seed: int, hops: bool = False):
        self.run_id = run_id
        self.control = RunControl(Planner(setup, seed, hops), setup.config.max_actions, setup.config.validation)
        self.T = None
        self.covariance = None
        self.drawn = None  # (K, 7) poses drawn from the particles (Estimate.drawn)
        self._candidate = -1

    def start(self, prior: pb.Estimate) -> pb.SlideCommand | None:
        return self._next(prior)

    def on_action(self, status: pb.ActionStatus, estimate: pb.Estimate, verdict: pb.Verdict) -> pb.SlideCommand | None:
        self.control.done(self._candidate, Outcome.parse(status.reason), codec.decode_verdict(verdict))
        return self._next(estimate)

    def on_check(self, events: pb.ContactEvents) -> pb.SlideCommand | None:
        """A validation touch's events (contact/checks): the next touch, or None."""
        check = self.control.checked(self._candidate, codec.decode_events(events, self.control.planner.setup.robot.nq))
        log.info("planner: validation touch %d: %s, error %s", check.action, check.outcome,
                 "none (no contact)" if check.error is None else f"{check.error * 1e3:.2f} mm")
        return self._plan()

    def _next(self, estimate: pb.Estimate) -> pb.SlideCommand | None:
        self.T = codec.best_pose(estimate)
        self.covariance = np.asarray(estimate.covariance).reshape(6, 6)
        self.drawn = codec.drawn_poses(estimate)
        return self._plan()

    def _plan(self) -> pb.SlideCommand | None:
        planned = self.control.next(self.T, self.covariance, self.drawn)
        if planned is None:
            return None
        self._candidate, cmd = planned
        return codec.encode_command(cmd, self._candidate)

    def candidates(self, t: float):
        """planner/candidates of the command last returned."""
        p = self.control.planner
        return scene.candidate_cloud(p.setup.candidates.r, p.choice, t)

    def stop(self, reason: str) -> None:
        self.control.stop(reason)

    def result(self) -> pb.RunResult:
        c = self.control
        res = pb.RunResult(run_id=self.run_id, converged=c.converged, stop_reason=c.stop_reason, actions=c.actions,
                           T_world_base=codec.encode_pose(self.T))
        if c.report is not None:
            codec.encode_validation(res, c.report)
        return res

    @property
    def exit_code(self) -> int:
        return 0 if self.control.stop_reason in (STOP_CONVERGED, STOP_MAX_ACTIONS) else 1


class Absences:
    """The services whose liveliness token is gone, since when; `dead(now)` names the first gone
    for longer than `grace` (s), for good as far as the run is concerned."""

    def __init__(self, grace: float):
        self.grace, self.since = grace, {}
        self.gone: str | None = None

    def on_alive(self, service: str, alive: bool, now: float) -> None:
        if alive and service in self.since:
            log.warning("planner: %s is back after %.1f s", service, now - self.since.pop(service))
        elif not alive and service not in self.since:
            log.warning("planner: %s's liveliness token is gone; the run ends for it if it is not back within %g s",
                        service, self.grace)
            self.since[service] = now

    def dead(self, now: float) -> str | None:
        if self.gone is None:
            self.gone = next((s for s, t in self.since.items() if now - t > self.grace), None)
        return self.gone


def run(node, spec) -> int:
    handler = PlannerHandler(spec.setup(), spec.run_id, spec.seed, driver_info(spec.driver).parks)
    got: dict[tuple[str, int], object] = {}
    absent = Absences(LINK_GRACE)

    config = spec.calibration_config
    # what each kept message must decode to: a message that does not is dropped (and logged) here,
    # inside the node's guard, never in the loop below
    nq = handler.control.planner.setup.robot.nq
    checks = {"status": lambda m: Outcome.parse(m.reason), "estimate": lambda m: codec.decode_update(m, config),
              "verdict": codec.decode_verdict, "checks": lambda m: codec.decode_events(m, nq)}

    def keep(kind):
        def fn(msg):
            checks[kind](msg)
            got[(kind, msg.action)] = msg
        return fn

    accepted = set()

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            keep("status")(msg)
        if msg.state != pb.ActionStatus.TOUCHING and msg.state != pb.ActionStatus.SLIDING:
            accepted.add(msg.action)  # accepted, refused or done: the driver has it

    def on_alive(service, alive):
        if service in topics.SERVICES:
            absent.on_alive(service, alive, time.monotonic())

    def dead():
        return absent.dead(time.monotonic())

    node.subscribe("driver/status", on_status)
    node.subscribe("estimator/estimate", keep("estimate"))
    node.subscribe("verifier/verdict", keep("verdict"))
    node.subscribe("contact/checks", keep("checks"))
    node.ready()

    def finish():
        res = handler.result()
        node.publish("run/result", res)
        log.info("planner: run ends after %d actions: %s", res.actions, res.stop_reason)
        return handler.exit_code

    others = [s for s in topics.SERVICES if s != "planner"]
    missing = node.wait_for(others, START_TIMEOUT)
    # once every service is up, so that a recorder on a host started after this one records it too
    node.publish("run/info", spec.run_info())
    setup = handler.control.planner.setup
    node.publish("run/scene", scene.run_scene(setup.env, setup.robot, time.time()))
    if spec.truth is not None:
        node.publish("run/truth", scene.truth_transform(spec.truth, time.time()))
    prior = node.query("estimator/estimate", START_TIMEOUT) if not missing else None
    if missing or prior is None:
        reason = f"services not up after {START_TIMEOUT:g} s: {', '.join(sorted(missing)) or 'estimator'}"
        log.error("planner: %s", reason)
        handler.T = np.array(spec.T_world_base_guess)
        handler.stop(reason)
        return finish()
    node.watch_alive(on_alive)
    cmd = handler.start(prior)
    while cmd is not None:
        if node.stopped.is_set():
            handler.stop("stopped")
            break
        k, t_end = cmd.action, time.monotonic() + ACTION_TIMEOUT
        node.publish("planner/candidates", handler.candidates(time.time()))
        node.publish("planner/plan", scene.plan_scene(cmd, handler.T, time.time()))
        for _ in range(ACK_TRIES):  # a command sent before the driver's subscription reached us is lost
            node.publish("driver/command", cmd)
            if node.spin(until=lambda: k in accepted or dead(), timeout=ACK_TIMEOUT):
                break
            log.warning("planner: the driver did not accept action %d within %g s; sending it again", k, ACK_TIMEOUT)
        if k not in accepted and not dead() and not node.stopped.is_set():
            handler.stop(f"the driver did not accept action {k} in {ACK_TRIES} tries of {ACK_TIMEOUT:g} s")
            break
        kinds = ("status", "checks") if cmd.validation else ("status", "estimate", "verdict")
        complete = node.spin(until=lambda: dead() or all((kind, k) in got for kind in kinds), timeout=ACTION_TIMEOUT)
        if gone := dead():
            handler.stop(f"service {gone} died during action {k}")
            break
        if node.stopped.is_set():
            handler.stop("stopped")
            break
        if not complete or time.monotonic() > t_end:
            handler.stop(f"action {k} got no {' and '.join(kinds)} within {ACTION_TIMEOUT:g} s")
            break
        if cmd.validation:
            got.pop(("status", k))
            cmd = handler.on_check(got.pop(("checks", k)))
        else:
            cmd = handler.on_action(*(got.pop((kind, k)) for kind in kinds))
    return finish()
