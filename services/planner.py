"""`selfcal service planner`: owns the loop of one run. Waits for the other services, then per
action: picks the next reference contact from the latest Estimate (Sec. V-B), sends the
SlideCommand, and waits for the driver's outcome, the Estimate and the Verdict; stops when the
verifier says so, the planner finds nothing feasible, max_actions is reached or a service
dies. Publishes RunInfo at the start and RunResult at the end."""

from __future__ import annotations

import logging
import time

import numpy as np

from selfcal_core.calibrate import STOP_CONVERGED, STOP_MAX_ACTIONS, Planner, RunControl, Setup
from selfcal_core.types import Outcome

from .wire import codec, topics
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["ACTION_TIMEOUT", "START_TIMEOUT", "PlannerHandler", "run"]

log = logging.getLogger(__name__)

START_TIMEOUT = 120.0  # s for the other services to come up (the estimator builds its SDF)
ACTION_TIMEOUT = 900.0  # s of wall time for one action's outcome, estimate and verdict


class PlannerHandler:
    """The planner's side of the run, without Zenoh: `start(prior)` and `on_action(status,
    estimate, verdict)` each return the next SlideCommand, or None once the run stops; `stop(reason)`
    ends it from outside (a dead service, a timeout); `result()` is the RunResult."""

    def __init__(self, setup: Setup, run_id: str, seed: int):
        self.run_id = run_id
        self.control = RunControl(Planner(setup, seed), setup.config.max_actions)
        self.T = None
        self.covariance = None
        self._candidate = -1

    def start(self, prior: pb.Estimate) -> pb.SlideCommand | None:
        return self._next(prior)

    def on_action(self, status: pb.ActionStatus, estimate: pb.Estimate, verdict: pb.Verdict) -> pb.SlideCommand | None:
        self.control.done(self._candidate, Outcome.parse(status.reason), codec.decode_verdict(verdict))
        return self._next(estimate)

    def _next(self, estimate: pb.Estimate) -> pb.SlideCommand | None:
        self.T, self.covariance = codec.decode_pose(estimate.T_world_base), np.asarray(estimate.covariance).reshape(6, 6)
        planned = self.control.next(self.T, self.covariance)
        if planned is None:
            return None
        self._candidate, cmd = planned
        return codec.encode_command(cmd, self._candidate)

    def stop(self, reason: str) -> None:
        self.control.stop(reason)

    def result(self) -> pb.RunResult:
        c = self.control
        return pb.RunResult(run_id=self.run_id, converged=c.converged, stop_reason=c.stop_reason, actions=c.actions,
                            T_world_base=codec.encode_pose(self.T))

    @property
    def exit_code(self) -> int:
        return 0 if self.control.stop_reason in (STOP_CONVERGED, STOP_MAX_ACTIONS) else 1


def run(node, spec) -> int:
    handler = PlannerHandler(spec.setup(), spec.run_id, spec.seed)
    got: dict[tuple[str, int], object] = {}
    dead: list[str] = []

    def keep(kind):
        def fn(msg):
            got[(kind, msg.action)] = msg
        return fn

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            keep("status")(msg)

    def on_alive(service, alive):
        if not alive and service in topics.SERVICES:
            dead.append(service)

    node.subscribe("driver/status", on_status)
    node.subscribe("estimator/estimate", keep("estimate"))
    node.subscribe("verifier/verdict", keep("verdict"))
    node.ready()
    node.publish("run/info", spec.run_info())

    def finish():
        res = handler.result()
        node.publish("run/result", res)
        log.info("planner: run ends after %d actions: %s", res.actions, res.stop_reason)
        return handler.exit_code

    others = [s for s in topics.SERVICES if s != "planner"]
    missing = node.wait_for(others, START_TIMEOUT)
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
        node.publish("driver/command", cmd)
        k, t_end = cmd.action, time.monotonic() + ACTION_TIMEOUT
        complete = node.spin(until=lambda: dead or all((kind, k) in got for kind in ("status", "estimate", "verdict")),
                             timeout=ACTION_TIMEOUT)
        if dead:
            handler.stop(f"service {dead[0]} died during action {k}")
            break
        if node.stopped.is_set():
            handler.stop("stopped")
            break
        if not complete or time.monotonic() > t_end:
            handler.stop(f"action {k} got no outcome, estimate and verdict within {ACTION_TIMEOUT:g} s")
            break
        cmd = handler.on_action(*(got.pop((kind, k)) for kind in ("status", "estimate", "verdict")))
    return finish()
