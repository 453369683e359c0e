"""`selfcal service driver`: executes SlideCommands on the simulated robot (MuJoCo or the
kinematic simulator, from the run spec). MuJoCo: every raw sample goes out on robot/state and the
contact service makes the observation; the kinematic simulator detects contact itself and sends
its events on driver/events. Commands run one at a time, in arrival order, on the main thread
(not in Zenoh's callbacks)."""

from __future__ import annotations

import logging
import queue

from selfcal_core.robot import RobotModel

from . import codec
from .proto import selfcal_v1_pb2 as pb

__all__ = ["run"]

log = logging.getLogger(__name__)

_STATES = {"approach": pb.ActionStatus.TOUCHING, "slide": pb.ActionStatus.SLIDING}


def run(node, spec) -> int:
    env = spec.environment()
    config = spec.calibration_config
    robot = RobotModel.load(config.robot)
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
    driver = spec.make_driver(robot, env, on_sample=on_sample if spec.driver == "mujoco" else None,
                              should_stop=node.stopped.is_set)
    commands: queue.Queue = queue.Queue()
    node.subscribe("driver/command", commands.put)
    log.info("driver: %s robot ready", spec.driver)
    while not node.stopped.is_set():
        try:
            msg = commands.get(timeout=0.2)
        except queue.Empty:
            continue
        try:
            cmd = codec.decode_command(msg)
        except ValueError as exc:
            log.error("driver: refused command %d: %s", msg.action, exc)
            node.publish("driver/status", pb.ActionStatus(action=msg.action, state=pb.ActionStatus.REFUSED,
                                                          reason=f"refused: bad command: {exc}"))
            continue
        current.update(action=cmd.action, phase="idle", samples=0)
        node.publish("driver/status", pb.ActionStatus(action=cmd.action, state=pb.ActionStatus.ACCEPTED))
        events = driver.execute(cmd)
        if spec.driver != "mujoco":
            node.publish("driver/events", codec.encode_events(events))
        stats = driver.stats()
        state = pb.ActionStatus.REFUSED if events.status.startswith("refused") else pb.ActionStatus.DONE
        status = pb.ActionStatus(action=cmd.action, state=state, reason=events.status, samples=current["samples"],
                                 max_contact_force_n=stats.get("max_contact_force_n", 0.0),
                                 max_true_contact_force_n=stats.get("max_true_contact_force_n", 0.0),
                                 sim_time_s=stats.get("sim_time_s", 0.0))
        node.publish("driver/status", status)
        log.info("driver: action %d %s (%d samples, %d events)", cmd.action, events.status, current["samples"],
                 events.count)
    return 0
