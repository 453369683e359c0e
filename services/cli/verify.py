"""`selfcal verify --calibration result.json`: re-check a stored calibration with a few touches at
places spread over the object (was it moved, was the robot bumped?); PASS exits 0, FAIL 1."""

from __future__ import annotations

import json
import os
import signal

import numpy as np

from ..wire.runspec import UsageError
from .common import EXIT_INTERRUPTED, add_run_args, confirm_motion, make_spec, out_dir, overrides
from .progress import sayer

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("verify", help="re-check a stored calibration with a few touches: PASS (exit 0) or FAIL (1)",
                       description="Touches the object where the stored T_world_base predicts its surface and "
                                   "compares; the calibration itself is not changed.")
    p.add_argument("--calibration", required=True, metavar="RESULT.json", help="the calibration to check")
    p.add_argument("--touches", type=int, help="how many (default validation.touches, 3)")
    p.add_argument("--tolerance", type=float, help="m a touch may be off (default validation.tolerance, 0.004)")
    add_run_args(p, "kinematic")


def _interrupt(*_):
    raise KeyboardInterrupt


def run(args) -> int:
    from selfcal_core.calibrate import prepare, run_validation
    from selfcal_core.robot import RobotModel

    if args.prior is not None or args.initial_guess is not None:
        raise UsageError("verify starts from --calibration: no --prior or --initial-guess")
    args.prior = args.calibration  # its estimate is the pose checked (and X_0 for the reach checks)
    ov = overrides(args)
    if args.touches is not None:
        ov["validation.touches"] = args.touches
    if args.tolerance is not None:
        ov["validation.tolerance"] = args.tolerance
    out = out_dir(args) + "-verify" if args.out is None else args.out
    spec = make_spec(args, ov, os.path.basename(out), out)
    os.makedirs(out, exist_ok=True)
    config, env = spec.calibration_config, spec.environment()
    with open(args.calibration) as f:
        stored = json.load(f)
    T = np.array(spec.T_world_base_guess)
    say = sayer(args.quiet)
    say(f"selfcal verify: {args.calibration} on {env.name}, {config.validation.touches} touches, tolerance "
        f"{100 * config.validation.tolerance:.2f} cm")
    robot = RobotModel.load(config.robot)
    setup = prepare(config, env, robot, T)
    confirm_motion(spec, args, say)
    driver = spec.make_driver(robot, env)

    def show(c):
        err = "no contact" if c.error is None else f"off by {100 * c.error:+.2f} cm"
        say(f"check {c.action}: {c.outcome} at {np.round(c.r_world, 3).tolist()}: {err}")

    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        val = run_validation(setup, driver, T, args.seed, np.asarray(stored["covariance"]), show)
    except KeyboardInterrupt:
        say("selfcal verify: interrupted")
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
        driver.close()
    report = {"calibration": os.path.abspath(args.calibration), **val.to_json(), **driver.stats()}
    path = os.path.join(out, "verify.json")
    with open(path, "w") as f:
        json.dump(report, f, indent=2)
    if not val.checks:
        say("FAIL: no place to touch was feasible under the calibration")
    elif val.passed:
        say(f"PASS: {len(val.checks)} touches within {100 * val.tolerance:.2f} cm "
            f"(largest {100 * report['max_abs_error_m']:.2f} cm)")
    else:
        say(f"FAIL: {len(val.failed())} of {len(val.checks)} touches off by more than {100 * val.tolerance:.2f} cm "
            f"or without contact: the object or the robot moved, re-calibrate (--prior {args.calibration})")
    say(f"wrote {path}")
    return 0 if val.passed else 1
