"""Offline replay of a recorded run: the recorded ContactEvents go through the same Estimator and
Verifier handlers the live services run (`selfcal_core.calibrate`), as fast as the machine
allows. With the recorded config the Estimates and Verdicts come out bit for bit as recorded
(same device); with overrides (`filter.particles`, `filter.sigma_p`, `sdf.resolution`, ...) the
run is re-estimated. The actions themselves cannot change: they were taken on the robot."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from typing import Callable

import numpy as np

from selfcal_core.calibrate import EstimationLoop, assess_run, event_poses, make_result, prepare
from selfcal_core.quality import Assessment
from selfcal_core.config import CalibrationConfig, ConfigError, from_dict
from selfcal_core.types import ActionRecord
from selfcal_core.validate import Validation
from services.wire import codec, topics
from services.wire.mcap import McapLog, Recording, read_recording
from services.wire.proto import selfcal_v1_pb2 as pb

__all__ = ["Recording", "Replayed", "SELECTION_SECTIONS", "read_recording", "replay", "result_json", "write_mcap"]

log = logging.getLogger(__name__)

# config sections that shaped only the actions and their observations on the robot: overriding
# them in a replay changes nothing (the recorded events are what they are). Not `robot`: its
# kinematics and P^e (ee_points) are the estimator's too.
SELECTION_SECTIONS = ("actions", "sim", "mujoco", "contact")
# Estimate fields that are measurements of the machine, not results
_TIMING_FIELDS = ("update_time_s",)


@dataclasses.dataclass
class Replayed:
    config: CalibrationConfig
    estimates: list[pb.Estimate]
    verdicts: list[pb.Verdict]
    clouds: list  # foxglove PointCloud per action, decimated as the live estimator does
    records: list[ActionRecord]
    converged: bool
    stop_reason: str
    wall_time_s: float
    device: str
    difference: str | None  # the first field that differs from the recording, with its action; None: none
    compared: int = 0  # actions whose Estimate and Verdict the recording holds and were compared
    quality: Assessment | None = None  # of the replayed estimate (assess_run)
    validation: Validation | None = None  # the recorded checks, for an identical replay


def _first_difference(recorded, replayed) -> str | None:
    """The name of the first field (of messages of one type) whose value differs, or None."""
    for field in recorded.DESCRIPTOR.fields:
        if field.name in _TIMING_FIELDS:
            continue
        if getattr(recorded, field.name) != getattr(replayed, field.name):
            return field.name
    return None


def replay(rec: Recording, overrides: dict | None = None, device: str | None = None,
           progress: Callable[[ActionRecord], None] | None = None) -> Replayed:
    """Re-run estimator and verifier over the recorded events, in action order, until the stop
    rule holds or the recording ends. Where the live run's checks sent it back to its actions, an
    identical replay goes on with it; one that differs stops where its own rule holds."""
    from selfcal_core.scene import load_scene

    overrides = dict(overrides or {})
    if device is not None:
        overrides["device"] = device
    try:
        config = from_dict(rec.config).replace(**overrides)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    T_guess = codec.decode_pose(rec.info.T_world_base_guess)
    T_true = rec.T_world_base_true
    env = load_scene(rec.info.object).env
    t0 = time.perf_counter()
    setup = prepare(config, env, None, T_guess)
    loop = EstimationLoop(setup, T_guess, int(rec.info.seed), T_true)
    out = Replayed(config, [], [], [], loop.records, False, "recording ended", 0.0, setup.device, None)
    cloud_rng = np.random.default_rng(int(rec.info.seed))  # the live estimator's
    failed_checks = {c.action for c in rec.result.earlier_checks} if rec.result is not None else set()
    for k in sorted(rec.events):
        ta = time.perf_counter()
        ev = codec.decode_events(rec.events[k], setup.robot.nq)
        cmd = rec.commands.get(k)
        u, v = loop.update(k, cmd.candidate if cmd else -1, ev.outcome, event_poses(setup.robot, ev), ev.contact,
                           t_start=ta)
        est = codec.encode_update(u, config)
        verdict = codec.encode_verdict(k, v)
        out.estimates.append(est)
        out.verdicts.append(verdict)
        out.clouds.append(codec.cloud_message(loop.estimator.pf.particles_numpy(), cloud_rng, time.time()))
        recorded = (rec.estimates.get(k), rec.verdicts.get(k))
        if out.difference is None and out.compared == len(out.records) - 1 and None not in recorded:
            # (the recording of a run cut short ends with events whose Estimate or Verdict it lacks)
            for kind, was, mine in zip(("Estimate", "Verdict"), recorded, (est, verdict)):
                field = _first_difference(was, mine)
                if field is not None:
                    out.difference = f"action {k}: {kind}.{field}"
                    break
            else:
                out.compared += 1
        if progress:
            progress(loop.records[-1])
        later = [a for a in rec.events if a > k]
        if loop.converged and loop.stop.gated and out.difference is None and later:
            # the live run went on from here: its checks failed, or none could be planned
            if any(k < a < min(later) for a in failed_checks):
                loop.stop.resume()
            else:
                loop.stop.ungate()
        elif loop.converged:
            out.converged, out.stop_reason = True, "converged"
            break
    if rec.result is not None and not out.converged and len(out.records) == rec.result.actions:
        # it ran out where the live run stopped: for the live run's reason (max_actions, ...), or
        # where the live run converged and this one did not
        out.stop_reason = ("recording ended" if rec.result.stop_reason == "converged" else rec.result.stop_reason)
    if out.difference is None and rec.result is not None and out.compared != rec.result.actions:
        out.difference = f"the recording ran {rec.result.actions} actions, the replay {len(out.records)}"
    # the recorded validation touches checked the recorded estimate: they stand for an identical replay
    out.validation = codec.decode_validation(rec.result) if rec.result is not None and out.difference is None else None
    out.quality = assess_run(config, env, setup.model.cloud, loop.records, T_true, out.validation)
    out.wall_time_s = time.perf_counter() - t0
    return out


def result_json(rec: Recording, r: Replayed) -> dict:
    res = make_result(r.config, r.records, codec.decode_pose(rec.info.T_world_base_guess), rec.T_world_base_true,
                      r.converged, r.stop_reason, r.wall_time_s, r.device, int(rec.info.seed), r.quality, r.validation)
    res.update(replay_of=os.path.abspath(rec.path), run_id=rec.info.run_id, identical_to_recording=r.difference is None,
               first_difference=r.difference)
    return res


def write_mcap(path: str, rec: Recording, r: Replayed) -> None:
    """The replayed run as its own MCAP: RunInfo with the effective config, the recorded
    commands and events, the replayed Estimates, particle clouds and Verdicts."""
    run_id = rec.info.run_id
    info = pb.RunInfo()
    info.CopyFrom(rec.info)
    info.config_json = json.dumps(r.config.to_dict())
    log_ = McapLog(path)
    try:
        t = time.time_ns()
        log_.write(topics.TOPICS["run/info"], info.SerializeToString(), t)
        for est, verdict, cloud in zip(r.estimates, r.verdicts, r.clouds):
            k = est.action
            for name, msg in (("driver/command", rec.commands.get(k)), ("contact/events", rec.events.get(k)),
                              ("estimator/estimate", est), ("estimator/particles", cloud),
                              ("verifier/verdict", verdict)):
                if msg is not None:
                    t += 1
                    log_.write(topics.TOPICS[name], msg.SerializeToString(), t)
        last = r.records[-1].estimate if r.records else codec.decode_pose(rec.info.T_world_base_guess)
        result = pb.RunResult(run_id=run_id, converged=r.converged, stop_reason=r.stop_reason,
                              actions=len(r.records), T_world_base=codec.encode_pose(last))
        log_.write(topics.TOPICS["run/result"], result.SerializeToString(), t + 1)
    finally:
        log_.close()
