"""`selfcal service verifier`: Confidence, Stability and Consistency of each Estimate, the next
sigma_t and the decision to stop (verifier/verdict)."""

from __future__ import annotations

import logging

from selfcal_core.calibrate import Verifier
from selfcal_core.config import CalibrationConfig

from .wire import codec
from .wire.proto import selfcal_v1_pb2 as pb

__all__ = ["VerifierHandler", "run"]

log = logging.getLogger(__name__)


class VerifierHandler:
    """`on_estimate(msg)`: the Verdict of an action's Estimate, None for the prior (action 0)."""

    def __init__(self, config: CalibrationConfig):
        self.config = config
        self.verifier = Verifier(config)

    def on_estimate(self, msg: pb.Estimate) -> pb.Verdict | None:
        if msg.action == 0:  # the prior, before any action
            return None
        v = self.verifier.handle(codec.decode_update(msg, self.config))
        log.info("verifier: action %d C%d S%d V%d [%d] sigma x%.2f%s", msg.action, v.confident, v.stable,
                 v.consistent, v.consecutive, v.sigma_scale, " terminate" if v.terminate else "")
        return codec.encode_verdict(msg.action, v)


def run(node, spec) -> int:
    handler = VerifierHandler(spec.calibration_config)

    def on_estimate(msg):
        verdict = handler.on_estimate(msg)
        if verdict is not None:
            node.publish("verifier/verdict", verdict)

    node.subscribe("estimator/estimate", on_estimate)
    node.ready()
    node.spin()
    return 0
