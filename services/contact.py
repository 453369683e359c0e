"""`selfcal service contact`: the contact detector as its own process. It turns the driver's raw
stream (robot/state, with the action's end on driver/status) into each action's ContactEvents
(contact/events); a driver that detects contact itself (the kinematic simulator) sends its events
on driver/events and they are passed on as they are. The events of validation touches go to
contact/checks instead, where the filter never reads them."""

from __future__ import annotations

import logging
import time

from selfcal_core.contact import ContactStream
from selfcal_core.drivers import driver_info
from selfcal_core.robot import RobotModel
from selfcal_core.types import Outcome

from .wire import codec
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["FLUSH_AFTER", "run"]

log = logging.getLogger(__name__)

FLUSH_AFTER = 2.0  # s an ended action waits for samples still on the way before it goes out without them


def run(node, spec) -> int:
    config = spec.calibration_config
    robot = RobotModel.load(config.robot)
    stream = ContactStream(robot, config.contact)
    spacing = {}  # action -> event spacing, from the commands
    checks = set()  # the actions that are validation touches: their events go to contact/checks
    waiting_since = [None]

    def out(events):
        if events is not None:
            waiting_since[0] = None
            check = events.action in checks
            node.publish("contact/checks" if check else "contact/events", codec.encode_events(events, check))
            log.info("contact: action %d %s, %d events (%d in contact)", events.action, events.outcome, events.count,
                     int(events.contact.sum()))

    def on_command(msg):
        spacing[msg.action] = msg.event_spacing
        if msg.validation:
            checks.add(msg.action)

    def on_state(msg):
        s = codec.decode_state(msg, robot.nq)
        out(stream.state(msg.action, msg.phase, spacing.get(msg.action, config.actions.event_spacing), s))

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            out(stream.done(msg.action, Outcome.parse(msg.reason), msg.samples))
            if stream.pending() is not None:
                waiting_since[0] = time.monotonic()

    def flush_late():
        pending = stream.pending()
        if pending and waiting_since[0] is not None and time.monotonic() - waiting_since[0] > FLUSH_AFTER:
            action, got, expected = pending
            log.warning("contact: action %d: %d of %d samples arrived; its events are made from those",
                        action, got, expected)
            out(stream.flush(action))

    if driver_info(spec.driver).streams_samples:
        node.subscribe("driver/command", on_command)
        node.subscribe("robot/state", on_state)
        node.subscribe("driver/status", on_status)
    else:  # the driver detects contact itself: its events are the observation
        node.subscribe("driver/events",
                       lambda msg: node.publish("contact/checks" if msg.validation else "contact/events", msg))
    node.ready()
    node.spin(idle=flush_late)
    return 0
