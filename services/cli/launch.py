"""`selfcal launch` and `selfcal demo`.

launch starts this machine's services as child processes (each its own OS process and Zenoh
session), waits for their liveliness tokens, follows the run on the bus, prints progress, writes
result.json when the planner ends the run, and stops them all. A child that dies aborts the run
with its name; children get SIGTERM if the launcher itself dies (PR_SET_PDEATHSIG), so none is
left behind."""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from selfcal_core.drivers import driver_info

from ..wire.runspec import RunSpec, UsageError
from .common import (add_rerun_arg, add_run_args, confirm_motion, exit_code, make_spec, out_dir, overrides,
                     rerun_stream, rerun_target)
from .progress import StartupProgress, progress_line, sayer, summary_lines
from .service import ended_within, exit_now

__all__ = ["add_parser", "free_port", "launch", "run"]

log = logging.getLogger(__name__)

STOP_GRACE = 15.0  # s a service gets to finish after SIGTERM (the driver ends its action) before SIGKILL
STACKS_GRACE = 1.0  # s a stuck service gets to write its threads' stacks to its log before SIGKILL
# s the launcher waits for the planner's own account of a run whose service died, beyond the
# planner's LINK_GRACE (it ends the run once the token has been gone that long, between two
# commands, and planning one takes seconds); then it writes its own
RESULT_GRACE = 10.0
END_MARGIN = 20.0  # s beyond the bounded stop and close before the launcher gives up on itself


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def launch(spec: RunSpec, roles: list[str], args, say) -> int:
    """Run `roles` of `spec` as child processes until the run ends. args: zenoh flags."""
    from selfcal_core.calibrate import assess_run, make_result
    from selfcal_core.robot import RobotModel

    from ..planner import LINK_GRACE
    from ..wire.follower import RunFollower
    from ..node import CLOSE_TIMEOUT, Node
    from ..wire import codec, topics
    from ..wire.proto import selfcal_v1_pb2 as pb
    from ..wire.session import load_run_key, make_run_key

    os.makedirs(os.path.join(spec.out, "logs"), exist_ok=True)
    spec_path = os.path.join(spec.out, "spec.json")
    spec.save(spec_path)
    zargs = []
    if args.connect:  # through a router: clients, so that everything goes where the router's ACL applies
        args.mode = args.mode or "client"
        zargs = [f for e in args.connect for f in ("--connect", e)] + ["--mode", args.mode]
    else:  # this launcher is the children's meeting point (--listen, or a free loopback port)
        args.listen = args.listen or [f"tcp/127.0.0.1:{free_port()}"]
        # its clients: every route goes through this router from the start, declared in order (a
        # subscription before its service's liveliness token). Peers linking to each other by
        # gossip mid-run switched routes under way: a recorder lost the start of robot/state
        zargs = ["--connect", args.listen[0], "--mode", "client"]
        args.mode = "router"
    if args.zenoh_config:
        zargs += ["--zenoh-config", args.zenoh_config]
    if args.zenoh_credentials:
        zargs += ["--zenoh-credentials", args.zenoh_credentials]
    key_path = args.run_key or (os.path.join(spec.out, "run.key") if set(roles) == set(topics.SERVICES) else None)
    run_key = None
    if key_path:
        run_key = load_run_key(key_path) if os.path.exists(key_path) else make_run_key(key_path)
        zargs += ["--run-key", key_path]
    else:
        say("note: no --run-key: this run's messages are not authenticated (give both launches one key file)")
    node = Node("launch", spec.run_id, args, run_key=run_key)
    cfg = spec.calibration_config
    T_true, T_guess = spec.truth, np.array(spec.T_world_base_guess)
    # the launcher that writes result.json assesses it: it needs the hand's poses of the events
    robot = RobotModel.load(cfg.robot) if "planner" in roles else None
    follower = RunFollower(T_true, robot)
    state = {"result": None, "status": {}, "cloud": None, "plan_from": T_guess, "commanded": 0, "lost": {},
             "contacts": None, "candidates": {}}
    view = _rerun_view(args, spec, T_true, T_guess)

    def follow(topic):
        def fn(msg):
            if topic == "driver/command":
                state["commanded"] = max(state["commanded"], msg.action)
            if topic == "contact/events":
                state["lost"][msg.action] = msg.lost_samples
            done = follower.on(topic, msg, time.monotonic())
            if done is None:
                return
            if view is not None:
                view.action(done.record.action, time.time_ns(), done.command, done.events, done.estimate,
                            done.verdict, state["cloud"], state["plan_from"], state["contacts"],
                            state["candidates"].pop(done.record.action, None))
                state["plan_from"] = done.record.estimate
            say(progress_line(done.record, cfg.convergence.consecutive))
        return fn

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            state["status"][msg.action] = msg

    for topic in ("driver/command", *RunFollower.KINDS):
        node.subscribe(topic, follow(topic))
    node.subscribe("driver/status", on_status)
    node.subscribe("contact/checks", lambda msg: state["lost"].__setitem__(msg.action, msg.lost_samples))
    node.subscribe("run/result", lambda msg: state.__setitem__("result", msg))
    if view is not None:
        node.subscribe("estimator/particles", lambda msg: state.__setitem__("cloud", codec.decode_point_cloud(msg)))
        node.subscribe("estimator/contacts", lambda msg: state.__setitem__("contacts", msg))
        node.subscribe("planner/candidates", lambda msg: state["candidates"].__setitem__(
            int(codec.cloud_fields(msg)["action"][0]), msg))
    node.ready()

    procs: dict[str, subprocess.Popen] = {}
    logs = []
    t0 = time.monotonic()
    try:
        for name in [s for s in topics.SERVICES if s in roles]:
            f = open(os.path.join(spec.out, "logs", f"{name}.log"), "w")
            logs.append(f)
            cmd = [sys.executable, "-m", "services.cli"] + (["-v"] if args.verbose else []) + [
                "service", name, "--spec", spec_path] + zargs
            procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent,
                                           env={**os.environ, "PYTHONUNBUFFERED": "1"})
        say(f"started {', '.join(f'{n} (pid {p.pid})' for n, p in procs.items())}; logs in {spec.out}/logs")

        startup = StartupProgress(procs, os.path.join(spec.out, "logs"), say, t0)
        up: set[str] = set()

        def on_alive(service, alive):
            (up.add if alive else up.discard)(service)
            startup.poll(up, time.monotonic())  # here: once the run is on, the inbox is seldom idle

        node.watch_alive(on_alive)

        def idle():
            for name, p in procs.items():
                if p.poll() is not None and "died" not in state:
                    state["died"] = (name, p.returncode, state["commanded"])
            startup.poll(up, time.monotonic())  # the waiting lines, while nothing else arrives

        node.spin(until=lambda: state["result"] is not None or "died" in state, idle=idle, idle_period=0.5)
        if state["result"] is None and "died" in state:  # the planner's may still come: it may be planning
            name, status, _ = state["died"]
            say(f"selfcal launch: service {name} ended (exit {status}); the run ends, see {spec.out}/logs/{name}.log")
            if name != "planner":
                node.spin(until=lambda: state["result"] is not None, timeout=LINK_GRACE + RESULT_GRACE)
        res = state["result"]
        if res is not None:
            # the last action's messages come from other processes than the result
            node.spin(until=lambda: len(follower.records) >= res.actions, timeout=10.0)
            converged, cause = res.converged, res.stop_reason
        elif "died" in state:
            name, _, k = state["died"]
            done = {r.action for r in follower.records}
            when = "before the first action" if not k else (f"after action {k}" if k in done else f"during action {k}")
            converged, cause = False, f"service {name} died {when}"
        else:
            converged, cause = False, "interrupted"
            say("selfcal launch: interrupted; stopping the services")
        say(f"run ended: {cause} after {len(follower.records)} actions")
        if "planner" in roles:
            validation = None if res is None else codec.decode_validation(res)
            quality = assess_run(cfg, spec.environment(), robot.cloud, follower.records, T_true, validation)
            result = make_result(cfg, follower.records, T_guess, T_true, converged, cause, time.monotonic() - t0,
                                 cfg.device, spec.seed, quality, validation)
            last = max(state["status"].values(), key=lambda m: m.action, default=None)
            if last is not None and driver_info(spec.driver).streams_samples:
                result.update(codec.action_stats(last))
            result["run_id"], result["services"] = spec.run_id, {n: p.pid for n, p in procs.items()}
            result["lost_samples"] = sum(state["lost"].values())  # robot/state samples the contact service missed
            path = os.path.join(spec.out, "result.json")
            with open(path, "w") as f:
                json.dump(result, f, indent=2)
            error = "" if result["translation_error_m"] is None else (
                f"error {result['translation_error_m'] * 100:.2f} cm, {result['rotation_error_rad']:.4f} rad; ")
            for line in summary_lines(result, cfg.contact.force_limit):
                say(line)
            say(f"{error}wrote {path}")
        rc = exit_code(converged, cause)
    finally:
        # each group's stop is bounded (STOP_GRACE, then SIGKILL), and so is the close: a
        # launcher still here past all of that is stuck itself, and ends with its stacks
        with ended_within(2 * (STOP_GRACE + STACKS_GRACE) + CLOSE_TIMEOUT + END_MARGIN):
            _stop(procs, os.path.join(spec.out, "logs"))
            for f in logs:
                f.close()
            closed = node.close()
        if "recorder" in roles:
            say(f"recorded {os.path.join(spec.out, 'run.mcap')}")
    if not closed:
        exit_now(rc)
    return rc


def _rerun_view(args, spec: RunSpec, T_true: np.ndarray, T_guess: np.ndarray):
    """A RunView of the run for --rerun (the launcher sees every action's messages), or None."""
    stream = rerun_stream(getattr(args, "rerun", None), spec.run_id)
    if stream is None:
        return None
    from replay.view import RunView
    from selfcal_core.robot import RobotModel

    view = RunView(stream, RobotModel.load(spec.calibration_config.robot), spec.environment(), T_true)
    view.prior(T_guess)
    return view


def _stop(procs: dict[str, subprocess.Popen], log_dir: str) -> None:
    """SIGTERM to every child, the recorder last (so that it records the others' last words);
    SIGKILL to one that has not ended after STOP_GRACE, once it has logged where it was stuck."""
    _terminate({n: p for n, p in procs.items() if n != "recorder"}, log_dir)
    _terminate({n: p for n, p in procs.items() if n == "recorder"}, log_dir)


def _terminate(procs: dict[str, subprocess.Popen], log_dir: str) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    t_end = time.monotonic() + STOP_GRACE
    for name, p in procs.items():
        try:
            p.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGUSR1)  # its threads' stacks, to its log (faulthandler)
            try:
                p.wait(STACKS_GRACE)
            except subprocess.TimeoutExpired:
                pass
            log.warning("launch: %s (pid %d) did not stop within %g s of SIGTERM; killing it (where it was: the "
                        "end of %s)", name, p.pid, STOP_GRACE, os.path.join(log_dir, f"{name}.log"))
            p.kill()
            p.wait()


def add_parser(sub) -> None:
    from .zenoh_args import add_zenoh_args

    for name, default, text in (
            ("launch", "kinematic", "start this machine's services as processes, run one calibration, stop them"),
            ("demo", "mujoco", "launch everything here: MuJoCo, the table, peers on 127.0.0.1, no router")):
        p = sub.add_parser(name, help=text, description=text)
        add_run_args(p, default)
        add_rerun_arg(p)
        if name == "launch":
            p.add_argument("--role", help="comma-separated services to start here (default all: "
                                          "recorder,driver,contact,estimator,verifier,planner)")
            p.add_argument("--run-id", help="the run's name on the bus (two launches of one run must agree; "
                                            "default: the output folder's name)")
            p.add_argument("--run-key", metavar="FILE", help="the run's key, made here if FILE does not exist (mode "
                                                            "0600): every message carries its MAC and services drop "
                                                            "those without; give two launches of one run the same "
                                                            "file (default with all roles here: OUT/run.key)")
            add_zenoh_args(p)


def run(args) -> int:
    from ..wire import topics

    rerun_target(getattr(args, "rerun", None))
    if args.command == "demo":
        args.role, args.run_id, args.connect, args.listen, args.run_key = None, None, None, None, None
        args.zenoh_config = args.zenoh_credentials = None
        args.mode, args.multicast_scouting = None, False
    roles = topics.SERVICES if not args.role else [r.strip() for r in args.role.split(",")]
    bad = [r for r in roles if r not in topics.SERVICES]
    if bad:
        raise UsageError(f"--role {args.role}: unknown {', '.join(bad)}; expected some of {', '.join(topics.SERVICES)}")
    if not args.connect and args.mode not in (None, "router"):
        raise UsageError(f"--mode {args.mode} without --connect: this launcher is its services' router "
                         "(give --connect ENDPOINT to meet elsewhere)")
    out = out_dir(args)
    spec = make_spec(args, overrides(args), args.run_id or os.path.basename(out.rstrip("/")), out)
    say = sayer(args.quiet)
    say(f"selfcal {args.command}: run {spec.run_id}, {spec.object}, {spec.driver} driver, "
        f"M={spec.calibration_config.filter.particles}, services here: {', '.join(roles)}")
    if "driver" in roles:
        confirm_motion(spec, args, say)
    return launch(spec, list(roles), args, say)
