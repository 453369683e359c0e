"""The `selfcal` command line."""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import sys
import time

import numpy as np

__all__ = ["main"]


from .runspec import UsageError

def _parse_set(items: list[str]) -> dict:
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


def progress_line(r, consecutive: int) -> str:
    """One action's line (calibrate, launch, replay)."""
    v = r.verdict
    error = "" if r.translation_error_m is None else (
        f"  error {r.translation_error_m * 100:5.2f} cm {r.rotation_error_rad:.4f} rad")
    return (f"action {r.action:3d}  {r.status:<12.40s} events {r.events:2d} ({r.contacts} contact)  "
            f"sigma x{r.sigma_scale:.2f}  C{int(v.confident)} S{int(v.stable)} V{int(v.consistent)} "
            f"[{v.consecutive}/{consecutive}]{error}  ({r.wall_time_s:.1f} s)")


def _rerun_arg(p) -> None:
    p.add_argument("--rerun", metavar="save:PATH|spawn|connect:ADDR",
                   help="show the run in Rerun: write an .rrd file, spawn a viewer, or stream to a viewer's address "
                        "(rerun+http://HOST:9876/proxy)")


def rerun_stream(target: str | None, name: str):
    """The Rerun RecordingStream --rerun asks for, or None."""
    if not target:
        return None
    from replay.view import open_recording_stream

    kind, _, arg = target.partition(":")
    if kind == "save" and arg:
        return open_recording_stream(name, save=arg)
    if kind == "spawn" and not arg:
        return open_recording_stream(name, spawn=True)
    if kind == "connect" and arg:
        return open_recording_stream(name, connect=arg)
    raise UsageError(f"--rerun {target!r}: expected save:PATH, spawn or connect:ADDR")


def _rerun_view(stream, robot, env, T_true, T_guess):
    """Shows each action in Rerun from the messages the recorder wrote: view(msgs by topic name)."""
    from replay.view import RunView, decode_point_cloud

    view = RunView(stream, robot, env, T_true)
    view.prior(T_guess)
    prev = [np.asarray(T_guess)]

    def show(msgs: dict):
        from . import codec

        est = msgs["estimator/estimate"]
        view.action(est.action, time.time_ns(), msgs["driver/command"], msgs["contact/events"], est,
                    msgs["verifier/verdict"], decode_point_cloud(msgs["estimator/particles"]), prev[0])
        prev[0] = codec.decode_pose(est.T_world_base)

    return show


def _calibrate_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="run one simulated calibration in this process",
                       description="Touch-based self-calibration of T_world_base against a known object, "
                                   "with a simulated robot: the exact kinematic touch simulator or MuJoCo physics.")
    _run_args(p, "kinematic")
    p.add_argument("--render", metavar="DIR", help="with --driver mujoco: save a few frames per action (needs EGL or "
                                                   "OSMesa; skipped with a warning where there is none)")
    _rerun_arg(p)


def _overrides(args) -> dict:
    overrides = _parse_set(args.set)
    for key, value in (("filter.particles", args.particles), ("max_actions", args.max_actions),
                       ("device", args.device)):
        if value is not None:
            overrides[key] = value
    return overrides


def _calibrate(args) -> int:
    from selfcal_core.calibrate import pose_errors, prepare, run_calibration
    from selfcal_core.robot import RobotModel

    from .runspec import make_spec

    if args.render and args.driver != "mujoco":
        raise UsageError("--render needs --driver mujoco")
    out = _out_dir(args)
    spec = make_spec(args, _overrides(args), os.path.basename(out), out)
    os.makedirs(out, exist_ok=True)
    config, env = spec.calibration_config, spec.environment()
    T_true, T_guess = np.array(spec.T_world_base_true), np.array(spec.T_world_base_guess)
    robot = RobotModel.load(config.robot)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    say(f"selfcal: {env.name}, M={config.filter.particles}, L={config.robot.ee_points}, "
        f"SDF {config.sdf.resolution * 1e3:.1f} mm, seed {args.seed}")
    setup = prepare(config, env, robot, T_guess)
    e0 = pose_errors(T_guess, T_true)
    say(f"device {setup.device}; initial error {e0[0] * 100:.1f} cm, {e0[1]:.3f} rad")
    driver = spec.make_driver(robot, env, render_dir=args.render)

    stream = rerun_stream(args.rerun, os.path.basename(out))
    show = None if stream is None else _rerun_view(stream, robot, env, T_true, T_guess)
    from .recorder import RunRecorder

    recorder = RunRecorder(os.path.join(out, "run.mcap"), spec)

    def observe(*action):
        msgs = recorder(*action)
        if show:
            show(msgs)

    result = None
    try:
        result = run_calibration(setup, driver, T_guess, args.seed, T_true,
                                 lambda r: say(progress_line(r, config.convergence.consecutive)), observe)
    finally:
        recorder.close(result)  # a run cut short keeps its recording up to there
    path = os.path.join(out, "result.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    stop = {"converged": "converged", "max_actions": "stopped at --max-actions"}.get(
        result["stop_reason"], f"stopped ({result['stop_reason']})")
    say(f"{stop} after {result['actions']} actions "
        f"({result['contacts_per_action']:.1f} contacts/action, {result['wall_time_s']:.0f} s): "
        f"error {result['translation_error_m'] * 100:.2f} cm, {result['rotation_error_rad']:.4f} rad")
    if "sim_time_s" in result:
        per_action = result["sim_time_s"] / max(1, result["actions"])
        say(f"simulated {result['sim_time_s']:.0f} s ({per_action:.1f} s per action); "
            f"largest measured contact force {result['max_contact_force_n']:.1f} N "
            f"(limit {config.contact.force_limit:g} N)")
    say(f"estimate T_world_base xyz {np.round(result['estimate']['xyz'], 4).tolist()} "
        f"quat_xyzw {np.round(result['estimate']['quat_xyzw'], 4).tolist()}")
    say(f"wrote {path} and {os.path.join(out, 'run.mcap')}")
    return 0


def _run_args(p, driver_default: str) -> None:
    """The flags that define a run (shared by calibrate and launch)."""
    p.add_argument("--config", help="TOML file with [filter], [sdf], [convergence], [actions], [sim], [mujoco], "
                                    "[contact], [robot]")
    p.add_argument("--object", default="table", help="built-in object (table, shelf, nightstand, winerack, "
                                                     "beanbag) or a mesh file (STL/OBJ/PLY/GLB) in metres")
    p.add_argument("--true-pose", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), type=float,
                   help="T_world_base of the simulated robot (m, rad); default: the object's placement")
    p.add_argument("--initial-error", nargs=2, metavar=("TRANS", "ROT"), type=float,
                   help="half-widths of the uniform initial error per axis (default 0.15 m 0.15 rad)")
    p.add_argument("--initial-guess", nargs=6, metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"), type=float,
                   help="the initial guess X_0 itself instead of a random one")
    p.add_argument("--driver", default=driver_default, choices=["kinematic", "mujoco"],
                   help=f"the robot: the exact kinematic touch simulator or the MuJoCo physics simulation "
                        f"(impedance control, wrist force/torque sensor, contact detector); default {driver_default}")
    p.add_argument("--particles", type=int, help="M (default 100000)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (default)")
    p.add_argument("--max-actions", type=int)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config key, e.g. filter.sigma_p=0.004")
    p.add_argument("--out", help="output folder (default runs/<time>-<object>-s<seed>)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def _launch_parser(sub) -> None:
    from .zenoh_args import add_zenoh_args

    for name, default, text in (
            ("launch", "kinematic", "start this machine's services as processes, run one calibration, stop them"),
            ("demo", "mujoco", "launch everything here: MuJoCo, the table, peers on 127.0.0.1, no router")):
        p = sub.add_parser(name, help=text, description=text)
        _run_args(p, default)
        _rerun_arg(p)
        if name == "launch":
            p.add_argument("--role", help="comma-separated services to start here (default all: "
                                          "recorder,driver,contact,estimator,verifier,planner)")
            p.add_argument("--run-id", help="the run's name on the bus (two launches of one run must agree; "
                                            "default: the output folder's name)")
            add_zenoh_args(p)
    p = sub.add_parser("service", help="run one service in this process (what launch starts)")
    p.add_argument("name", help="recorder, driver, contact, estimator, verifier or planner")
    p.add_argument("--spec", required=True, help="the run's spec.json (written by launch)")
    add_zenoh_args(p)
    p = sub.add_parser("router", help="a Zenoh router for services on several machines")
    add_zenoh_args(p)


def _out_dir(args) -> str:
    return args.out or os.path.join(
        "runs", f"{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}-{os.path.basename(args.object).split('.')[0]}"
                f"-s{args.seed}")


def _launch(args) -> int:
    from . import topics
    from .launch import launch
    from .runspec import make_spec

    if args.command == "demo":
        args.role, args.run_id, args.connect, args.listen = None, None, None, None
        args.zenoh_config = args.zenoh_credentials = None
        args.mode, args.multicast_scouting = "peer", False
    roles = topics.SERVICES if not args.role else [r.strip() for r in args.role.split(",")]
    bad = [r for r in roles if r not in topics.SERVICES]
    if bad:
        raise UsageError(f"--role {args.role}: unknown {', '.join(bad)}; expected some of {', '.join(topics.SERVICES)}")
    out = _out_dir(args)
    spec = make_spec(args, _overrides(args), args.run_id or os.path.basename(out.rstrip("/")), out)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    say(f"selfcal {args.command}: run {spec.run_id}, {spec.object}, {spec.driver} driver, "
        f"M={spec.calibration_config.filter.particles}, services here: {', '.join(roles)}")
    return launch(spec, list(roles), args, say)


def _replay_parser(sub) -> None:
    from .zenoh_args import add_zenoh_args

    p = sub.add_parser("replay", help="re-run the estimator and verifier over a recorded run (run.mcap)",
                       description="Replay a recorded run: its ContactEvents through the estimator and verifier. "
                                   "Without --set the Estimates and Verdicts must come out as recorded; with --set "
                                   "the run is re-estimated under the new parameters. --republish instead plays "
                                   "the recorded messages back onto Zenoh.")
    p.add_argument("mcap", help="the run's run.mcap")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config key, e.g. filter.particles=20000")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: the recorded run's)")
    p.add_argument("--out", help="output folder (default: replay-<time> next to the recording)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--republish", action="store_true", help="publish the recorded messages onto Zenoh instead")
    p.add_argument("--rate", type=float, default=1.0, help="with --republish: speed factor (0: as fast as possible)")
    p.add_argument("--run-id", help="with --republish: publish under this run id (default: the recorded one)")
    _rerun_arg(p)
    add_zenoh_args(p)
    p = sub.add_parser("bench", help="benchmarks: `bench accuracy` (the paper's Table II), `bench sweep` (Fig. 5)")
    b = p.add_subparsers(dest="bench", required=True)
    a = b.add_parser("accuracy", help="calibrate every object x seed, tabulate errors against the paper's")
    a.add_argument("--objects", default="table,shelf,nightstand,winerack,beanbag")
    a.add_argument("--seeds", type=int, default=5, help="seeds 1..N per object (default 5)")
    a.add_argument("--driver", default="mujoco", choices=["kinematic", "mujoco"])
    a.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key, for every run")
    a.add_argument("--jobs", type=int, default=1, help="runs at a time (each its own process)")
    a.add_argument("--out", default="bench/accuracy", help="output folder; an interrupted bench resumes there")
    w = b.add_parser("sweep", help="one parameter over its values, re-estimating an accuracy bench's recorded runs "
                                   "(the paper's Fig. 5 and Table I)")
    w.add_argument("--param", metavar="NAME[=V1,V2,...]",
                   help="sdf_resolution, ee_points, sigma_p (default values: the paper's) or any config key with "
                        "its values, e.g. filter.delta_p=0.002,0.005")
    w.add_argument("--from", dest="source", default="bench/accuracy",
                   help="the accuracy bench's folder, or a sweep pack (.npz) from --pack")
    w.add_argument("--pack", metavar="FILE.npz", help="instead: write what the sweep needs of the recordings (events' "
                                                      "Gamma(q), meshes, P^e) for a machine with numpy, warp and "
                                                      "trimesh only, then run the sweep there with --from FILE.npz")
    w.add_argument("--objects", default="table,shelf,nightstand,winerack,beanbag")
    w.add_argument("--seeds", type=int, default=5, help="seeds 1..N per object (default 5)")
    w.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: each recorded run's)")
    w.add_argument("--jobs", type=int, default=1, help="replays at a time (each its own process)")
    w.add_argument("--out", help="output folder (default bench/sweep-NAME); an interrupted sweep resumes there")
    p = sub.add_parser("report", help="errors-vs-actions figure (errors.png) and report.md of a recorded run")
    p.add_argument("mcap", help="the run's run.mcap (or a replay.mcap)")
    p.add_argument("--out", help="output folder (default: next to the recording)")
    p = sub.add_parser("view", help="show a recorded run (run.mcap) in Rerun")
    p.add_argument("mcap", help="the run's run.mcap (or a replay.mcap)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="RUN.rrd", help="write a Rerun file")
    g.add_argument("--spawn", action="store_true", help="open a Rerun viewer")
    g.add_argument("--connect", metavar="ADDR", help="stream to a viewer (rerun+http://HOST:9876/proxy)")


def _replay(args) -> int:
    from replay import SELECTION_SECTIONS, read_recording, replay, republish, result_json, write_mcap

    rec = read_recording(args.mcap)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if args.republish:
        sent = republish(rec, args, args.run_id, args.rate)
        say(f"republished {sent} messages of run {rec.info.run_id} as {args.run_id or rec.info.run_id}")
        return 0
    overrides = _parse_set(args.set)
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.mcap)),
                                   f"replay-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    say(f"selfcal replay: run {rec.info.run_id}, {len(rec.events)} recorded actions"
        + (f", with {', '.join(f'{k}={v}' for k, v in overrides.items())}" if overrides else ""))
    shaped = sorted(k for k in overrides if k.split(".")[0] in SELECTION_SECTIONS)
    if shaped:
        say(f"note: {', '.join(shaped)} shaped the actions and their observations on the robot; a replay reuses "
            f"the recorded events, so this changes nothing here")
    consecutive = overrides.get("convergence.consecutive", rec.config["convergence"]["consecutive"])
    r = replay(rec, overrides, args.device, lambda a: say(progress_line(a, consecutive)))
    os.makedirs(out, exist_ok=True)
    result = result_json(rec, r)
    with open(os.path.join(out, "result.json"), "w") as f:
        json.dump(result, f, indent=2)
    write_mcap(os.path.join(out, "replay.mcap"), rec, r)
    stream = rerun_stream(args.rerun, f"{rec.info.run_id}-replay")
    if stream is not None:
        from replay.view import view_recording

        view_recording(read_recording(os.path.join(out, "replay.mcap")), stream)
        stream.flush()
    recorded_wall = (rec.messages[-1][1] - rec.messages[0][1]) * 1e-9 if rec.messages else 0.0
    say(f"replayed {len(r.records)} actions in {r.wall_time_s:.1f} s (the recorded run took {recorded_wall:.0f} s); "
        f"{r.stop_reason}" + (f", error {result['translation_error_m'] * 100:.2f} cm "
                               f"{result['rotation_error_rad']:.4f} rad" if result["translation_error_m"] is not None
                               else ""))
    if r.difference is None:
        say("identical to the recording: every Estimate and Verdict bit for bit")
    else:
        say(f"differs from the recording, first at {r.difference}")
    say(f"wrote {os.path.join(out, 'result.json')} and {os.path.join(out, 'replay.mcap')}")
    return 0 if overrides or r.difference is None else 1


def _view(args) -> int:
    from replay import read_recording
    from replay.view import open_recording_stream, view_recording

    rec = read_recording(args.mcap)
    stream = open_recording_stream(rec.info.run_id, save=args.save, spawn=args.spawn, connect=args.connect)
    shown = view_recording(rec, stream)
    stream.flush()
    print(f"selfcal view: run {rec.info.run_id}, {shown} actions" + (f"; wrote {args.save}" if args.save else ""),
          flush=True)
    return 0


def _report(args) -> int:
    from replay import read_recording, write_report

    rec = read_recording(args.mcap)
    png, md = write_report(rec, args.out or os.path.dirname(os.path.abspath(args.mcap)))
    print(f"selfcal report: wrote {png} and {md}", flush=True)
    return 0


def _bench(args) -> int:
    from .bench import SWEEPS, accuracy, sweep

    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    say = lambda m: print(m, flush=True)  # noqa: E731
    if args.bench == "accuracy":
        _parse_set(args.set)  # refused here, not once per run
        summary = accuracy(objects, args.seeds, args.driver, args.set, args.jobs, args.out, say)
        return 0 if all(s["failed"] == 0 for s in summary.values()) else 1
    if args.pack:
        from .bench import write_pack

        write_pack(args.source, objects, args.seeds, args.pack, say)
        return 0
    if not args.param:
        raise UsageError("bench sweep: --param NAME[=V1,V2,...] is required (or --pack FILE)")
    name, sep, raw = args.param.partition("=")
    if not sep and name not in SWEEPS:
        raise UsageError(f"--param {args.param!r}: expected one of {', '.join(SWEEPS)} or KEY=V1,V2,...")
    key = SWEEPS[name][0] if name in SWEEPS else name
    values = [_parse_set([f"{key}={v}"]).popitem()[1] for v in raw.split(",")] if sep else SWEEPS[name][1]
    from selfcal_core.config import CalibrationConfig, ConfigError

    try:  # a bad key or value is refused before any replay
        for v in values:
            CalibrationConfig().replace(**{key: v})
    except ConfigError as exc:
        raise UsageError(f"--param {args.param!r}: {exc}") from None
    summary = sweep(name, values, args.source, objects, args.seeds, args.jobs, args.out or f"bench/sweep-{name}",
                    args.device, say)
    return 0 if all(s["failed"] == 0 for s in summary) else 1


def _service(args) -> int:
    from .launch import service

    return service(args.name, args)


def _router(args) -> int:
    from .launch import router

    return router(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="selfcal", description="Touch-based robot-environment self-calibration")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)
    _calibrate_parser(sub)
    _launch_parser(sub)
    _replay_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # a service logs what it does (launch keeps it in logs/NAME.log); the other commands print progress
    quiet = logging.INFO if args.command in ("service", "router") else logging.WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose else quiet,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return {"calibrate": _calibrate, "launch": _launch, "demo": _launch, "service": _service,
                "router": _router, "replay": _replay, "view": _view,
                "report": _report, "bench": _bench}[args.command](args)
    except (UsageError, ValueError, FileNotFoundError) as exc:
        print(f"selfcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"selfcal {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
