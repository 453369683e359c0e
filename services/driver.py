"""`selfcal service driver`: executes SlideCommands on the run's arm (a driver of
`selfcal_core.drivers`, named by the run spec). A driver that streams its raw samples sends each
on robot/state and the contact service makes the observation; one that detects contact itself
sends its events on driver/events. Commands run one at a time, in arrival order, on the main
thread."""

from __future__ import annotations

import logging

from selfcal_core.drivers import driver_info
from selfcal_core.drivers.skill import ArmFault
from selfcal_core.types import OutcomeKind

from .wire import codec
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["run"]

log = logging.getLogger(__name__)

_STATES = {"approach": pb.ActionStatus.TOUCHING, "slide": pb.ActionStatus.SLIDING}


def run(node, spec) -> int:
    streams = driver_info(spec.driver).streams_samples
    current = {"action": 0, "phase": "idle", "seq": 0, "samples": 0}

    def on_sample(state, phase):
        if phase != current["phase"]:
            current["phase"] = phase
            if phase in _STATES:
                node.publish("driver/status", pb.ActionStatus(action=current["action"], state=_STATES[phase]))
        node.publish("robot/state", codec.encode_state(state, current["seq"], current["action"], phase))
        current["seq"] += 1
        current["samples"] += 1

    # on SIGINT/SIGTERM an action under way is cut short: the arm stops and goes home
    driver = spec.make_driver(on_sample=on_sample if streams else None, should_stop=node.stopped.is_set)

    def on_command(msg):
        if msg.action <= current["action"]:  # sent again: the planner missed the acceptance
            log.warning("driver: action %d was already accepted; not executed again", msg.action)
            node.publish("driver/status", pb.ActionStatus(action=msg.action, state=pb.ActionStatus.ACCEPTED))
            return
        try:
            cmd = codec.decode_command(msg)
        except ValueError as exc:
            log.error("driver: refused command %d: %s", msg.action, exc)
            node.publish("driver/status", pb.ActionStatus(action=msg.action, state=pb.ActionStatus.REFUSED,
                                                          reason=f"refused: bad command: {exc}"))
            return
        current.update(action=cmd.action, phase="idle", samples=0)
        node.publish("driver/status", pb.ActionStatus(action=cmd.action, state=pb.ActionStatus.ACCEPTED))
        try:
            events = driver.execute(cmd)
        except (ArmFault, ValueError) as exc:  # the arm stopped itself or must not go on: the run ends
            log.error("driver: action %d: %s", cmd.action, exc)
            fault["error"] = str(exc)
            node.stopped.set()
            return
        if not streams:
            node.publish("driver/events", codec.encode_events(events, cmd.validation))
        stats = driver.stats()
        state = pb.ActionStatus.REFUSED if events.outcome.kind is OutcomeKind.REFUSED else pb.ActionStatus.DONE
        node.publish("driver/status", pb.ActionStatus(
            action=cmd.action, state=state, reason=str(events.outcome), samples=current["samples"],
            max_contact_force_n=stats.get("max_contact_force_n", 0.0),
            max_true_contact_force_n=stats.get("max_true_contact_force_n", 0.0), sim_time_s=stats.get("sim_time_s", 0.0)))
        log.info("driver: action %d %s (%d samples, %d events)", cmd.action, events.outcome, current["samples"],
                 events.count)

    fault = {"error": None}
    node.subscribe("driver/command", on_command)
    node.ready()
    log.info("driver: %s robot ready", spec.driver)
    try:
        node.spin()
    finally:
        driver.close()
    return 1 if fault["error"] else 0
