"""`selfcal service driver`: executes SlideCommands on the run's arm (a driver of
`selfcal_core.drivers`, named by the run spec). A driver that streams its raw samples sends each
on robot/state and the contact service makes the observation; one that detects contact itself
sends its events on driver/events. Commands run one at a time, in arrival order, on the main
thread. The stream goes out in batches (`BATCH` samples, or fewer where the phase or the action
changes, and before any status), each sample numbered: the contact service can tell a gap. For
viewers, the links' poses every scene.LINKS_PERIOD of robot time (robot/links; a driver that
does not stream: at each action's last event). An arm left waiting at its last action's start
goes home after `mujoco.park_timeout` without a command, and when the service stops."""

from __future__ import annotations

import logging
import time

from selfcal_core.drivers import driver_info
from selfcal_core.drivers.skill import ArmFault
from selfcal_core.robot import RobotModel

from .wire import codec, scene
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["BATCH", "run"]

log = logging.getLogger(__name__)

_STATES = {"approach": pb.ActionStatus.TOUCHING, "slide": pb.ActionStatus.SLIDING}
BATCH = 100  # samples a robot/state message carries (0.1 s at 1 kHz; the contact service waits for the action's end)


def run(node, spec) -> int:
    streams = driver_info(spec.driver).streams_samples
    robot = RobotModel.load(spec.calibration_config.robot)
    # held: the start-up's samples (the tare) wait for the first command, which comes once every
    # service of the run is up; sent at once, a recorder still starting would miss them
    current = {"action": 0, "phase": "idle", "seq": 0, "samples": 0, "links_at": float("-inf"), "last": 0,
               "ended": time.monotonic(), "held": True}
    batch = []  # samples of current's action and phase not sent yet

    def send():
        while batch and not current["held"]:
            part = batch[:BATCH]
            node.publish("robot/state", codec.encode_states(part, current["seq"], current["action"], current["phase"]))
            current["seq"] += len(part)
            del batch[:BATCH]

    def status(msg):
        send()
        node.publish("driver/status", msg)

    def on_sample(state, phase):
        if phase != current["phase"]:
            send()
            current["phase"] = phase
            if phase in _STATES:
                status(pb.ActionStatus(action=current["action"], state=_STATES[phase]))
        batch.append(state)
        current["samples"] += 1
        if state.stamp - current["links_at"] >= scene.LINKS_PERIOD:
            current["links_at"] = state.stamp
            node.publish("robot/links", scene.link_transforms(robot, state.q, time.time()))
        if len(batch) >= BATCH:
            send()

    # on SIGINT/SIGTERM an action under way is cut short: the arm stops and goes home
    driver = spec.make_driver(robot, on_sample=on_sample if streams else None, should_stop=node.stopped.is_set)

    def on_command(msg):
        if msg.action <= current["last"]:  # sent again: the planner missed the acceptance
            log.warning("driver: action %d was already accepted; not executed again", msg.action)
            status(pb.ActionStatus(action=msg.action, state=pb.ActionStatus.ACCEPTED))
            return
        try:
            cmd = codec.decode_command(msg)
        except ValueError as exc:
            log.error("driver: refused command %d: %s", msg.action, exc)
            status(pb.ActionStatus(action=msg.action, state=pb.ActionStatus.REFUSED, reason=f"refused: bad command: {exc}"))
            return
        current["held"] = False
        send()
        current.update(action=cmd.action, phase="idle", samples=0, last=cmd.action)
        status(pb.ActionStatus(action=cmd.action, state=pb.ActionStatus.ACCEPTED))
        try:
            events = driver.execute(cmd)
        except (ArmFault, ValueError) as exc:  # the arm stopped itself or must not go on: the run ends
            send()
            log.error("driver: action %d: %s", cmd.action, exc)
            fault["error"] = str(exc)
            node.stopped.set()
            return
        if not streams:
            node.publish("driver/events", codec.encode_events(events, cmd.validation))
            if events.count:
                node.publish("robot/links", scene.link_transforms(robot, events.q[-1], time.time()))
        status(codec.action_end(cmd.action, events.outcome, current["samples"], driver.stats()))
        current["ended"] = time.monotonic()
        log.info("driver: action %d %s (%d samples, %d events)", cmd.action, events.outcome, current["samples"],
                 events.count)

    fault = {"error": None}
    park_timeout = spec.calibration_config.mujoco.park_timeout

    def homeward():  # the way home after an action is no action's (as the settling at the start)
        send()
        current.update(action=0, phase="idle")

    def idle():  # an arm left waiting at its last action's start goes home (a no-op at home)
        if time.monotonic() - current["ended"] >= park_timeout:
            homeward()
            try:
                driver.go_home()
            except ArmFault as exc:
                log.error("driver: on the way home: %s", exc)
                fault["error"] = str(exc)
                node.stopped.set()

    node.subscribe("driver/command", on_command)
    node.ready()
    log.info("driver: %s robot ready", spec.driver)
    try:
        node.spin(idle=idle)
    finally:
        current["held"] = False  # a run that never began: its start-up's samples are still the record's
        homeward()
        driver.close()
        send()
    return 1 if fault["error"] else 0
