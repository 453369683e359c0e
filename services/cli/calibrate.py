"""`selfcal calibrate`: one calibration in this process, recorded as the services would."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np

from ..wire.runspec import UsageError
from .common import (add_rerun_arg, add_run_args, confirm_motion, exit_code, make_spec, out_dir, overrides,
                     rerun_stream, rerun_target)
from .progress import progress_line, sayer, summary_lines

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="run one calibration in this process",
                       description="Touch-based self-calibration of T_world_base against a known object, "
                                   "with a simulated robot (the exact kinematic touch simulator, MuJoCo physics) "
                                   "or a real Franka (--driver franka --robot-ip IP --initial-guess ...).")
    add_run_args(p, "kinematic")
    p.add_argument("--render", metavar="DIR", help="with --driver mujoco: save a few frames per action (needs EGL or "
                                                   "OSMesa; skipped with a warning where there is none)")
    add_rerun_arg(p)


def _rerun_view(stream, robot, env, T_true, T_guess):
    """Shows each action in Rerun from the messages the recorder wrote: view(msgs by topic name)."""
    from replay.view import RunView

    from ..wire import codec

    view = RunView(stream, robot, env, T_true)
    view.prior(T_guess)
    prev = [np.asarray(T_guess)]

    def show(msgs: dict):
        est = msgs["estimator/estimate"]
        view.action(est.action, time.time_ns(), msgs["driver/command"], msgs["contact/events"], est,
                    msgs["verifier/verdict"], codec.decode_point_cloud(msgs["estimator/particles"]), prev[0],
                    msgs["estimator/contacts"], msgs["planner/candidates"])
        prev[0] = codec.decode_pose(est.T_world_base)

    return show


def run(args) -> int:
    from selfcal_core.calibrate import assess_run, make_result, pose_errors, prepare, run_calibration
    from selfcal_core.drivers.skill import ArmFault
    from selfcal_core.robot import RobotModel

    from ..wire.mcap import RunRecorder

    if args.render and args.driver != "mujoco":
        raise UsageError("--render needs --driver mujoco")
    rerun_target(args.rerun)
    out = out_dir(args)
    spec = make_spec(args, overrides(args), os.path.basename(out), out)
    os.makedirs(out, exist_ok=True)
    config, env = spec.calibration_config, spec.environment()
    T_true, T_guess = spec.truth, np.array(spec.T_world_base_guess)
    robot = RobotModel.load(config.robot)
    say = sayer(args.quiet)
    say(f"selfcal: {env.name}, M={config.filter.particles}, L={config.robot.ee_points}, "
        f"SDF {config.sdf.resolution * 1e3:.1f} mm, seed {args.seed}")
    setup = prepare(config, env, robot, T_guess)
    if T_true is None:
        say(f"device {setup.device}; prior centred on --initial-guess, +-{config.initial_error_trans * 100:.0f} cm, "
            f"+-{config.initial_error_rot:.2f} rad")
    else:
        e0 = pose_errors(T_guess, T_true)
        say(f"device {setup.device}; initial error {e0[0] * 100:.1f} cm, {e0[1]:.3f} rad")
    confirm_motion(spec, args, say)
    driver = spec.make_driver(robot, env, render_dir=args.render)

    stream = rerun_stream(args.rerun, os.path.basename(out))
    show = None if stream is None else _rerun_view(stream, robot, env, T_true, T_guess)
    recorder = RunRecorder(os.path.join(out, "run.mcap"), spec, setup)

    def observe(*action):
        msgs = recorder(*action, driver_stats=driver.stats())
        if show:
            show(msgs)

    records, t0 = [], time.perf_counter()

    def progress(r):
        records.append(r)
        say(progress_line(r, config.convergence.consecutive))

    result = None
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        try:
            result = run_calibration(setup, driver, T_guess, args.seed, T_true, progress, observe)
        except ArmFault as exc:  # the skill stopped the arm where it is: the run ends, said plainly
            say(f"selfcal calibrate: the arm was stopped: {exc}")
            raise _Ended(f"fault: {exc}") from None
    except (KeyboardInterrupt, _Ended) as exc:
        reason = exc.reason if isinstance(exc, _Ended) else "interrupted"
        result = make_result(config, records, T_guess, T_true, False, reason, time.perf_counter() - t0,
                             setup.device, args.seed, assess_run(config, env, setup.model.cloud, records, T_true))
        result.update(driver.stats())
    finally:
        signal.signal(signal.SIGTERM, previous)
        recorder.close(result)  # a run cut short keeps its recording up to there
        driver.close()
    path = os.path.join(out, "result.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    stop = {"converged": "converged", "max_actions": "stopped at --max-actions without converging"}.get(
        result["stop_reason"], f"stopped ({result['stop_reason']})")
    error = ("" if T_true is None else
             f": error {result['translation_error_m'] * 100:.2f} cm, {result['rotation_error_rad']:.4f} rad")
    say(f"{stop} after {result['actions']} actions "
        f"({result['contacts_per_action']:.1f} contacts/action, {result['wall_time_s']:.0f} s){error}")
    for line in summary_lines(result, config.contact.force_limit):
        say(line)
    say(f"wrote {path} and {os.path.join(out, 'run.mcap')}")
    return exit_code(result["converged"], result["stop_reason"])


def _interrupt(*_):
    raise KeyboardInterrupt


class _Ended(Exception):
    """The run ended before its loop did, for `reason` (its result's stop_reason)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason
