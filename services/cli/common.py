"""What several verbs share: the flags that define a run, --set, --rerun, the output folder,
and building the run's spec from them."""

from __future__ import annotations

import datetime
import json
import os

import numpy as np

from selfcal_core.config import ROBOT_PRESETS
from selfcal_core.drivers import DRIVERS

from ..wire.runspec import RunSpec, UsageError

__all__ = ["EXIT_CONVERGED", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_NOT_CONVERGED", "EXIT_USAGE", "add_rerun_arg",
           "confirm_motion", "exit_code", "add_run_args", "make_spec", "out_dir", "overrides", "parse_set", "rerun_stream", "rerun_target"]


# exit codes of the verbs that run a calibration (calibrate, launch, demo)
EXIT_CONVERGED = 0  # stopped by the convergence criteria
EXIT_FAILED = 1  # a service died, a run could not be completed
EXIT_USAGE = 2  # a bad argument, file or config: one line on stderr
EXIT_NOT_CONVERGED = 3  # ran to its end (--max-actions, nothing left to try) without converging
EXIT_INTERRUPTED = 130  # SIGINT or SIGTERM


def exit_code(converged: bool, stop_reason: str) -> int:
    """The exit status that says how a run ended (its result.json's `converged`, `stop_reason`)."""
    if converged:
        return EXIT_CONVERGED
    if stop_reason in ("interrupted", "stopped"):
        return EXIT_INTERRUPTED
    if stop_reason == "max_actions" or stop_reason.startswith("planner:"):
        return EXIT_NOT_CONVERGED
    return EXIT_FAILED


def parse_set(items: list[str]) -> dict:
    """--set KEY=VALUE: VALUE as a TOML value (0.004, 20000, true, "sparsity"), else a string."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    out = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw  # a bare string
    return out


def add_rerun_arg(p) -> None:
    p.add_argument("--rerun", metavar="save:PATH|spawn|connect:ADDR",
                   help="show the run in Rerun: write an .rrd file, spawn a viewer, or stream to a viewer's address "
                        "(rerun+http://HOST:9876/proxy)")


def rerun_target(target: str | None) -> tuple[str, str] | None:
    """--rerun's (kind, argument), or None without it; a malformed one is refused here, before
    any work (the verbs check it first)."""
    if not target:
        return None
    kind, _, arg = target.partition(":")
    if kind == "spawn" and not arg:
        from replay.view import no_display

        why = no_display()
        if why:
            raise UsageError(f"--rerun spawn: {why}; use --rerun save:RUN.rrd, or after the run "
                             f"`selfcal view OUT/run.mcap --serve` for the web viewer")
    if (kind in ("save", "connect") and arg) or (kind == "spawn" and not arg):
        return kind, arg
    raise UsageError(f"--rerun {target!r}: expected save:PATH, spawn or connect:ADDR")


def rerun_stream(target: str | None, name: str):
    """The Rerun RecordingStream --rerun asks for, or None."""
    parsed = rerun_target(target)
    if parsed is None:
        return None
    from replay.view import open_recording_stream

    kind, arg = parsed
    if kind == "save":
        return open_recording_stream(name, save=arg)
    if kind == "spawn":
        return open_recording_stream(name, spawn=True)
    return open_recording_stream(name, connect=arg)


def add_run_args(p, driver_default: str) -> None:
    """The flags that define a run (shared by calibrate, launch and demo)."""
    p.add_argument("--config", help="TOML file with [filter], [sdf], [convergence], [actions], [sim], [mujoco], "
                                    "[contact], [robot] (`selfcal config show` lists every key)")
    p.add_argument("--object", default="table", help="built-in object (table, shelf, nightstand, winerack, "
                                                     "beanbag), the built-in workcell (a table with a box and a "
                                                     "post on it), a mesh file (STL/OBJ/PLY/GLB) in metres, or a "
                                                     "scene file (.toml) placing several")
    p.add_argument("--true-pose", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), type=float,
                   help="T_world_base of the simulated robot (m, rad); default: the object's placement")
    p.add_argument("--initial-error", nargs=2, metavar=("TRANS", "ROT"), type=float,
                   help="half-widths of the uniform initial error per axis (default 0.15 m 0.15 rad)")
    p.add_argument("--initial-guess", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), type=float,
                   help="the initial guess X_0 itself instead of a random one")
    p.add_argument("--prior", metavar="RESULT.json",
                   help="start from a stored calibration (its estimate and covariance, inflated: prior_inflation, "
                        "prior_min_std_*) instead of the initial-error box: a re-calibration")
    p.add_argument("--driver", default=driver_default, choices=list(DRIVERS),
                   help="the robot: " + "; ".join(f"{d.name}: {d.description}" for d in DRIVERS.values())
                        + f" (default {driver_default})")
    p.add_argument("--robot", choices=sorted(ROBOT_PRESETS), help="the arm's built-in model (its robot.* keys; default "
                                                            "the config's, or fr3 with --driver franka)")
    p.add_argument("--ee-mesh", metavar="FILE", help="a tool on the hand (a probe): a closed mesh file in metres, "
                                                      "or 'probe' (a 12 cm stylus, 1 cm ball; robot.ee_mesh), at "
                                                      "--ee-pose in --ee-link")
    p.add_argument("--ee-link", metavar="LINK", help="the link the tool is fixed to (robot.ee_frame)")
    p.add_argument("--ee-pose", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
                   help="the tool's pose in that link, m and rad (robot.ee_mesh_pose)")
    p.add_argument("--robot-ip", metavar="IP", help="a real arm's address (the Franka's FCI)")
    p.add_argument("--dry-run", action="store_true", help="a real arm: connect and check it, plan and show each "
                                                          "action, never move")
    p.add_argument("--yes", action="store_true", help="a real arm: no confirmation before its first motion")
    p.add_argument("--particles", type=int, help="M (default 100000)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--max-actions", type=int)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config key, e.g. filter.sigma_p=0.004")
    p.add_argument("--out", help="output folder (default runs/<time>-<object>-s<seed>)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def overrides(args) -> dict:
    out = parse_set(args.set)
    for key, value in (("filter.particles", args.particles), ("max_actions", args.max_actions),
                       ("device", args.device)):
        if value is not None:
            out[key] = value
    return out


def out_dir(args) -> str:
    return args.out or os.path.join(
        "runs", f"{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.path.basename(args.object).split('.')[0]}"
                f"-s{args.seed}")


def _floats(values, n: int, name: str) -> np.ndarray:
    wrong = UsageError(f"{name} needs {n} finite numbers, got {' '.join(map(str, values))}")
    try:
        v = np.asarray(values, dtype=np.float64)
    except ValueError:  # a word among them
        raise wrong from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise wrong
    return v


def make_spec(args, overrides: dict, run_id: str, out: str) -> RunSpec:
    """From the calibrate/launch flags (--config, --object, --seed, --driver, --true-pose,
    --initial-error, --initial-guess); refuses an object the robot cannot reach."""
    from selfcal_core import se3
    from selfcal_core.calibrate import reach_radius
    from selfcal_core.config import ConfigError, load_config
    from selfcal_core.robot import RobotModel
    from selfcal_core.scene import load_scene

    from selfcal_core.drivers import driver_info

    info = driver_info(args.driver)
    # --robot's keys, then --set's; a --config file's robot stays unless --robot is given (a
    # Franka without either is taken for an FR3)
    name = args.robot or ("fr3" if args.driver == "franka" and not args.config else None)
    preset = dict(ROBOT_PRESETS[name]) if name else {}
    if info.contact_source != "wrench":  # the arm has no wrist sensor
        preset["contact.source"] = info.contact_source
    overrides = {**preset, **overrides}
    if args.ee_mesh is not None:
        # a file's path absolute: the services may start elsewhere
        overrides["robot.ee_mesh"] = args.ee_mesh if args.ee_mesh == "probe" else os.path.abspath(args.ee_mesh)
    if args.ee_link is not None:
        overrides["robot.ee_frame"] = args.ee_link
    if args.ee_pose is not None:
        overrides["robot.ee_mesh_pose"] = [float(v) for v in _floats(args.ee_pose, 6, "--ee-pose")]
    if info.simulated and (args.robot_ip or args.dry_run):
        raise UsageError(f"--robot-ip and --dry-run are for a real arm, not --driver {args.driver}")
    if not info.simulated:
        if not args.robot_ip:
            raise UsageError(f"--driver {args.driver} needs --robot-ip IP (the robot's address)")
        if args.initial_guess is None and args.prior is None:
            raise UsageError(f"--driver {args.driver}: a real arm has no ground truth; give --initial-guess X Y Z "
                             f"ROLL PITCH YAW, where its base is in the object's frame to a tape measure's worth, "
                             f"or --prior RESULT.json of an earlier calibration")
        if args.true_pose is not None:
            raise UsageError(f"--true-pose is a simulated robot's; --driver {args.driver} has none")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: expected an integer >= 0")
    if args.initial_error is not None:
        e = _floats(args.initial_error, 2, "--initial-error")
        overrides["initial_error_trans"], overrides["initial_error_rot"] = float(e[0]), float(e[1])
    if args.prior is not None and args.initial_guess is not None:
        raise UsageError("--prior and --initial-guess both say where to start: give one")
    try:
        config = load_config(args.config, overrides)
        T_prior = None
        if args.prior is not None:
            from selfcal_core.calibrate import prior_from_result

            try:
                with open(args.prior) as f:
                    T_prior, P = prior_from_result(json.load(f), config)
            except (OSError, ValueError) as exc:
                raise UsageError(f"--prior {args.prior}: {exc}") from None
            config = config.replace(prior_covariance=list(P))
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    try:
        scene = load_scene(args.object)
    except ValueError as exc:
        raise UsageError(f"--object: {exc}") from None
    env = scene.env
    if not info.simulated:
        T_true = None
    elif args.true_pose is not None:
        T_true = se3.pose_from_xyz_rpy(_floats(args.true_pose, 6, "--true-pose"))
    elif scene.T_world_base_default is not None:
        T_true = scene.T_world_base_default
    else:
        raise UsageError(f"--object {args.object}: a mesh file needs --true-pose (where the robot's base is), or a "
                         f"scene file with robot_base")
    rng = np.random.default_rng(args.seed)
    if T_prior is not None:
        T_guess = T_prior
    elif args.initial_guess is not None:
        T_guess = se3.pose_from_xyz_rpy(_floats(args.initial_guess, 6, "--initial-guess"))
    else:
        e = np.array([config.initial_error_trans] * 3 + [config.initial_error_rot] * 3)
        T_guess = se3.compose(T_true, se3.pose_from_xyz_rpy(rng.uniform(-1.0, 1.0, 6) * e))
    T_base = T_guess if T_true is None else T_true  # where the robot stands, or is believed to

    from selfcal_core.particle_filter import resolve_device
    from selfcal_core.resources import check_memory

    check_memory(config, resolve_device(config.device))  # here, before any service starts
    reach = reach_radius(RobotModel.load(config.robot))
    import trimesh

    gap = float(trimesh.proximity.closest_point(env.mesh, T_base[None, :3])[1][0])
    if gap > 0.9 * reach:
        raise UsageError(f"the robot at {np.round(T_base[:3], 3).tolist()} cannot reach {env.name}: its nearest "
                         f"point is {gap:.2f} m away, the hand reaches {reach:.2f} m")
    if env.mesh.contains(T_base[None, :3])[0]:
        raise UsageError(f"the robot base {np.round(T_base[:3], 3).tolist()} is inside {env.name}")
    if not config.sdf.exact:
        from selfcal_core.calibrate import sdf_region
        from selfcal_core.environment import sdf_lattice
        from selfcal_core.resources import check_sdf_memory

        check_sdf_memory(sdf_lattice(env, config.sdf, sdf_region(config, reach, T_guess))[1], config.sdf.resolution,
                         env.name)
    return RunSpec(run_id, args.object, int(args.seed), args.driver, None if T_true is None else tuple(map(float, T_true)),
                   tuple(map(float, T_guess)), config.to_dict(), out, args.robot_ip, bool(args.dry_run))


def confirm_motion(spec: RunSpec, args, say=print) -> None:
    """Before a real arm's first motion: the user types yes (or passed --yes); UsageError else."""
    from selfcal_core.drivers import driver_info

    if driver_info(spec.driver).simulated or spec.dry_run or args.yes:
        return
    import sys

    if not sys.stdin.isatty():
        raise UsageError("a real arm is about to move and there is no terminal to confirm on: pass --yes")
    say(f"The {spec.driver} arm at {spec.robot_ip} will move to its home pose, then touch and slide on {spec.object} "
        f"(force limit {spec.calibration_config.contact.force_limit:g} N). Keep the user stop in reach.")
    if input("Type yes to go on: ").strip().lower() != "yes":
        raise UsageError("not confirmed: the arm did not move")
