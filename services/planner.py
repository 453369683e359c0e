"""`selfcal service planner`: owns the loop of one run. Waits for the other services, then per
action: picks the next reference contact from the latest Estimate (Sec. V-B), sends the
SlideCommand, and waits for the driver's outcome, the Estimate and the Verdict; stops when the
verifier says so, the planner finds nothing feasible, max_actions is reached or a service
dies. Publishes RunInfo at the start and RunResult at the end."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from selfcal_core.calibrate import Planner, prepare
from selfcal_core.robot import RobotModel

from . import codec, topics
from .proto import selfcal_v1_pb2 as pb

__all__ = ["run"]

log = logging.getLogger(__name__)

START_TIMEOUT = 120.0  # s for the other services to come up (the estimator builds its SDF)
ACTION_TIMEOUT = 900.0  # s of wall time for one action's outcome, estimate and verdict


def run(node, spec) -> int:
    config = spec.calibration_config
    env, robot = spec.environment(), RobotModel.load(config.robot)
    setup = prepare(config, env, robot, np.array(spec.T_world_base_guess))
    planner = Planner(setup, spec.seed)
    got: dict[tuple[str, int], object] = {}
    cond = threading.Condition()
    dead: list[str] = []

    def keep(kind):
        def fn(msg):
            with cond:
                got[(kind, msg.action)] = msg
                cond.notify_all()
        return fn

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            keep("status")(msg)

    def on_alive(service, alive):
        if not alive and service in topics.SERVICES:
            with cond:
                dead.append(service)
                cond.notify_all()

    node.subscribe("driver/status", on_status)
    node.subscribe("estimator/estimate", keep("estimate"))
    node.subscribe("verifier/verdict", keep("verdict"))
    node.publish("run/info", spec.run_info())

    def finish(converged, reason, actions, T):
        node.publish("run/result", pb.RunResult(run_id=spec.run_id, converged=converged, stop_reason=reason,
                                                actions=actions, T_world_base=codec.encode_pose(T)))
        log.info("planner: run ends after %d actions: %s", actions, reason)
        return 0 if converged or reason == "max_actions" else 1

    others = [s for s in topics.SERVICES if s != "planner"]
    missing = node.wait_for(others, START_TIMEOUT)
    prior = node.query("estimator/estimate", START_TIMEOUT) if not missing else None
    if missing or prior is None:
        reason = f"services not up after {START_TIMEOUT:g} s: {', '.join(sorted(missing)) or 'estimator'}"
        log.error("planner: %s", reason)
        return finish(False, reason, 0, np.array(spec.T_world_base_guess))
    node.watch_alive(on_alive)
    T = codec.decode_pose(prior.T_world_base)
    cov = np.asarray(prior.covariance).reshape(6, 6)
    for k in range(1, config.max_actions + 1):
        if node.stopped.is_set():
            return finish(False, "stopped", k - 1, T)
        try:
            cand, cmd = planner.handle(T, cov)
        except RuntimeError as exc:
            return finish(False, f"planner: {exc}", k - 1, T)
        node.publish("driver/command", codec.encode_command(cmd, cand))
        t_end = time.monotonic() + ACTION_TIMEOUT
        with cond:
            ok = cond.wait_for(lambda: dead or node.stopped.is_set() or time.monotonic() > t_end or all(
                (kind, cmd.action) in got for kind in ("status", "estimate", "verdict")), ACTION_TIMEOUT)
            if dead:
                return finish(False, f"service {dead[0]} died during action {cmd.action}", k - 1, T)
            if not ok or node.stopped.is_set():
                return finish(False, f"action {cmd.action} got no outcome, estimate and verdict within "
                                     f"{ACTION_TIMEOUT:g} s", k - 1, T)
            status, est, verdict = (got.pop((kind, cmd.action)) for kind in ("status", "estimate", "verdict"))
        planner.selector.report(cand, status.reason)
        T, cov = codec.decode_pose(est.T_world_base), np.asarray(est.covariance).reshape(6, 6)
        if verdict.terminate:
            return finish(True, "converged", k, T)
    return finish(False, "max_actions", config.max_actions, T)
