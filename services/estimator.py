"""`selfcal service estimator`: the particle filter. One update per action's ContactEvents, with
the motion noise sigma_t the verifier set after the previous update; publishes the Estimate (and
for viewers the estimated base as a transform and a decimated particle cloud). Answers queries
for its latest Estimate (the prior, before the first action)."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from selfcal_core.calibrate import Estimator, prepare
from selfcal_core.robot import RobotModel

from . import codec
from .proto import selfcal_v1_pb2 as pb

__all__ = ["cloud_message", "estimate_message", "run"]

log = logging.getLogger(__name__)

CLOUD_POINTS = 2000  # particles sent to viewers per update
VERDICT_WAIT = 30.0  # s to wait for the previous action's verdict before updating without it


def estimate_message(action: int, res, d_e: np.ndarray, c_e: np.ndarray, config, sigma_scale: float,
                     update_time_s: float) -> pb.Estimate:
    """The Estimate of one filter update (the service's and replay's)."""
    f = config.filter
    return pb.Estimate(action=action, T_world_base=codec.encode_pose(res.estimate), variance=res.variance,
                       covariance=res.covariance.ravel(), sigma_trans=f.sigma_trans0 * sigma_scale,
                       sigma_rot=f.sigma_rot0 * sigma_scale, particles=f.particles, ess=res.ess, stages=res.stages,
                       consistency_distance=d_e, consistency_contact=np.asarray(c_e).astype(bool),
                       update_time_s=update_time_s)


def cloud_message(estimator: Estimator, rng: np.random.Generator, t: float):
    """A decimated particle cloud (CLOUD_POINTS base positions) for viewers; `rng` decides which."""
    particles = estimator.pf.particles_numpy()
    pick = rng.choice(len(particles), size=min(CLOUD_POINTS, len(particles)), replace=False)
    return codec.particle_cloud(particles[pick, :3], np.full(len(pick), 1.0 / len(particles)), t)


def run(node, spec) -> int:
    config = spec.calibration_config
    env, robot = spec.environment(), RobotModel.load(config.robot)
    T_guess = np.array(spec.T_world_base_guess)
    setup = prepare(config, env, robot, T_guess)
    estimator = Estimator(setup, T_guess, spec.seed)
    rng = np.random.default_rng(spec.seed)
    latest = [pb.Estimate(action=0, T_world_base=codec.encode_pose(estimator.estimate),
                          variance=np.diag(estimator.covariance), covariance=estimator.covariance.ravel(),
                          particles=config.filter.particles)]
    verdicts: dict[int, float] = {0: 1.0}
    have_verdict = threading.Condition()
    events: queue.Queue = queue.Queue()

    def on_verdict(msg):
        with have_verdict:
            verdicts[msg.action] = msg.sigma_scale
            have_verdict.notify_all()

    node.subscribe("verifier/verdict", on_verdict)
    node.subscribe("contact/events", events.put)
    node.serve("estimator/estimate", lambda: latest[0])
    log.info("estimator: %d particles on %s", config.filter.particles, setup.device)
    while not node.stopped.is_set():
        try:
            msg = events.get(timeout=0.2)
        except queue.Empty:
            continue
        ev = codec.decode_events(msg, robot.nq)
        with have_verdict:
            if not have_verdict.wait_for(lambda: ev.action - 1 in verdicts, VERDICT_WAIT):
                log.warning("estimator: no verdict for action %d; sigma_t stays x%.2f", ev.action - 1,
                            estimator.sigma_scale)
            estimator.sigma_scale = verdicts.get(ev.action - 1, estimator.sigma_scale)
        t0 = time.perf_counter()
        res, d_e, c_e = estimator.handle(ev)
        dt = time.perf_counter() - t0
        out = estimate_message(ev.action, res, d_e, c_e, config, estimator.sigma_scale, dt)
        latest[0] = out
        node.publish("estimator/estimate", out)
        now = time.time()
        node.publish("estimator/tf", codec.frame_transform(res.estimate, now))
        node.publish("estimator/particles", cloud_message(estimator, rng, now))
        log.info("estimator: action %d, %d events, update %.2f s, ESS %.0f", ev.action, ev.count, dt, res.ess)
    return 0
