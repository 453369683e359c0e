"""`selfcal service verifier`: Confidence, Stability and Consistency of each Estimate, the next
sigma_t and the decision to stop (verifier/verdict)."""

from __future__ import annotations

import logging

import numpy as np

from selfcal_core.calibrate import Verifier
from selfcal_core.particle_filter import StepResult

from . import codec

__all__ = ["run", "step_result"]

log = logging.getLogger(__name__)


def step_result(msg) -> StepResult:
    """The filter step an Estimate message reports (what the verifier judges)."""
    cov = np.asarray(msg.covariance, dtype=np.float64)
    if cov.shape != (36,):
        raise ValueError(f"Estimate.covariance: expected 36 values, got {cov.size}")
    return StepResult(codec.decode_pose(msg.T_world_base), cov.reshape(6, 6), msg.ess, 0.0, msg.stages)


def run(node, spec) -> int:
    verifier = Verifier(spec.calibration_config)

    def on_estimate(msg):
        if msg.action == 0:  # the prior, before any action
            return
        v = verifier.handle(step_result(msg), np.asarray(msg.consistency_distance),
                            np.asarray(msg.consistency_contact, dtype=np.int32))
        node.publish("verifier/verdict", codec.encode_verdict(msg.action, v))
        log.info("verifier: action %d C%d S%d V%d [%d] sigma x%.2f%s", msg.action, v.confident, v.stable,
                 v.consistent, v.consecutive, v.sigma_scale, " terminate" if v.terminate else "")

    node.subscribe("estimator/estimate", on_estimate)
    node.stopped.wait()
    return 0
