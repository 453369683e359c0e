"""`selfcal service contact`: the contact detector as its own process. It turns the driver's raw
stream (robot/state, with the action's end on driver/status) into each action's ContactEvents
(contact/events); a driver that detects contact itself (the kinematic simulator) sends its events
on driver/events and they are passed on as they are. The events of validation touches go to
contact/checks instead, where the filter never reads them.

The stream is reliable (blocking): a sample is late, not lost, and one a broken link lost comes
back from the driver's cache once the link is back (`node.Node`). An ended
action whose samples are not all in waits for them until none has arrived for `FLUSH_AFTER`;
then its events are made from what came, and `lost_samples` in them says how many never did (the
samples' numbers show each gap as it opens)."""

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

FLUSH_AFTER = 10.0  # s without a sample before an ended action goes out without the ones still missing


def run(node, spec) -> int:
    config = spec.calibration_config
    robot = RobotModel.load(config.robot)
    stream = ContactStream(robot, config.contact)
    spacing = {}  # action -> event spacing, from the commands
    checks = set()  # the actions that are validation touches: their events go to contact/checks
    last_arrival = [time.monotonic()]
    seq = {"next": 0}  # the number of the next sample expected

    def out(events, lost=0):
        if events is not None:
            check = events.action in checks
            msg = codec.encode_events(events, check)
            msg.lost_samples = lost
            node.publish("contact/checks" if check else "contact/events", msg)
            log.info("contact: action %d %s, %d events (%d in contact)", events.action, events.outcome, events.count,
                     int(events.contact.sum()))

    def on_command(msg):
        spacing[msg.action] = msg.event_spacing
        if msg.validation:
            checks.add(msg.action)

    def on_state(msg):
        samples = codec.decode_states(msg, robot.nq)
        last_arrival[0] = time.monotonic()
        if msg.seq > seq["next"]:
            log.warning("contact: robot/state samples %d to %d never arrived (action %d, %s)", seq["next"],
                        msg.seq - 1, msg.action, msg.phase)
        seq["next"] = msg.seq + msg.count
        event_spacing = spacing.get(msg.action, config.actions.event_spacing)
        for s in samples:
            out(stream.state(msg.action, msg.phase, event_spacing, s))

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            out(stream.done(msg.action, Outcome.parse(msg.reason), msg.samples))

    def flush_late():
        pending = stream.pending()
        if pending and time.monotonic() - last_arrival[0] > FLUSH_AFTER:
            action, got, expected = pending
            log.warning("contact: action %d: %d of its %d samples arrived (none for %g s); its events are made "
                        "from those", action, got, expected, FLUSH_AFTER)
            out(stream.flush(action), lost=expected - got)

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
