"""`selfcal launch`, `selfcal demo`, `selfcal service NAME` and `selfcal router`.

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
import threading
import time

import numpy as np

from . import codec, topics
from .proto import selfcal_v1_pb2 as pb
from .runspec import RunSpec, UsageError

__all__ = ["free_port", "launch", "router", "service"]

log = logging.getLogger(__name__)

STOP_GRACE = 15.0  # s a service gets to finish after SIGTERM (the driver ends its action) before SIGKILL


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service(name: str, args) -> int:
    """One service in this process (what `launch` starts as a child)."""
    from . import contact, driver, estimator, planner, recorder, verifier
    from .node import Node

    runs = {"driver": driver.run, "contact": contact.run, "estimator": estimator.run, "planner": planner.run,
            "verifier": verifier.run, "recorder": recorder.run}
    if name not in runs:
        raise UsageError(f"unknown service {name!r}: expected one of {', '.join(topics.SERVICES)}")
    spec = RunSpec.load(args.spec)
    node = Node(name, spec.run_id, args)
    try:
        return runs[name](node, spec)
    finally:
        node.close()


def router(args) -> int:
    """A Zenoh router (a Python session in router mode; there is no zenohd on PyPI)."""
    import zenoh

    from .node import zenoh_config

    args.mode = "router"

    session = zenoh.open(zenoh_config(args))
    stopped = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopped.set())
    print(f"selfcal router: listening on {', '.join(args.listen or ['tcp/127.0.0.1 (a free port)'])}", flush=True)
    stopped.wait()
    session.close()
    return 0


def _die_with_parent() -> None:
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def launch(spec: RunSpec, roles: list[str], args, say) -> int:
    """Run `roles` of `spec` as child processes until the run ends. args: zenoh flags."""
    from selfcal_core.calibrate import ActionRecord, make_result, pose_errors

    from .cli import progress_line
    from .node import Node

    os.makedirs(os.path.join(spec.out, "logs"), exist_ok=True)
    spec_path = os.path.join(spec.out, "spec.json")
    spec.save(spec_path)
    zargs = []
    if args.connect:  # through a router: clients, so that everything goes where the router's ACL applies
        args.mode = args.mode or "client"
        zargs = [f for e in args.connect for f in ("--connect", e)] + ["--mode", args.mode]
    else:  # this launcher is the children's meeting point; they find each other through it
        args.listen = [f"tcp/127.0.0.1:{free_port()}"]
        zargs = ["--connect", args.listen[0]]
    if args.zenoh_config:
        zargs += ["--zenoh-config", args.zenoh_config]
    if args.zenoh_credentials:
        zargs += ["--zenoh-credentials", args.zenoh_credentials]
    node = Node("launch", spec.run_id, args)
    cfg = spec.calibration_config
    T_true, T_guess = np.array(spec.T_world_base_true), np.array(spec.T_world_base_guess)
    history: list[ActionRecord] = []
    lock = threading.Lock()
    state = {"result": None, "status": {}, "events": {}, "estimate": {}, "verdict": {}, "command": {}, "t_cmd": {}}
    done = threading.Event()
    view = _rerun_view(args, spec, T_true, T_guess)
    latest_cloud = [None]
    plan_from = {"T": T_guess}

    def complete(k: int) -> None:
        """Record action k once its events, estimate and verdict are all in (they come from three
        processes and may arrive in any order)."""
        with lock:
            if not all(k in state[kind] for kind in ("events", "estimate", "verdict")):
                return
            ev, est, vm = (state[kind].pop(k) for kind in ("events", "estimate", "verdict"))
            cmd = state["command"].pop(k, None)
            v = codec.decode_verdict(vm)
            T = codec.decode_pose(est.T_world_base)
            rec = ActionRecord(k, cmd.candidate if cmd else -1, ev.status, len(ev.events),
                               sum(e.contact for e in ev.events), v.sigma_scale, v, T, est.ess,
                               time.monotonic() - state["t_cmd"].pop(k, time.monotonic()), stages=est.stages)
            rec.translation_error_m, rec.rotation_error_rad = pose_errors(T, T_true)
            history.append(rec)
            if view is not None:
                view.action(k, time.time_ns(), cmd, ev, est, vm, latest_cloud[0], plan_from["T"])
                plan_from["T"] = T
        say(progress_line(rec, cfg.convergence.consecutive))

    def on_command(msg):
        with lock:
            state["command"][msg.action], state["t_cmd"][msg.action] = msg, time.monotonic()

    def store(kind):
        def fn(msg):
            with lock:
                state[kind][msg.action] = msg
            complete(msg.action)
        return fn

    def on_status(msg):
        if msg.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED):
            with lock:
                state["status"][msg.action] = msg

    def on_result(msg):
        state["result"] = msg
        done.set()

    node.subscribe("driver/command", on_command)
    node.subscribe("driver/status", on_status)
    node.subscribe("contact/events", store("events"))
    node.subscribe("estimator/estimate", store("estimate"))
    node.subscribe("verifier/verdict", store("verdict"))
    node.subscribe("run/result", on_result)
    if view is not None:
        from replay.view import decode_point_cloud

        node.subscribe("estimator/particles", lambda msg: latest_cloud.__setitem__(0, decode_point_cloud(msg)))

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
        while not done.wait(0.5):
            for name, p in procs.items():
                if p.poll() is not None:
                    say(f"selfcal launch: service {name} died (exit {p.returncode}); aborting the run, see "
                        f"{spec.out}/logs/{name}.log")
                    return 1
            if node.stopped.is_set():
                say("selfcal launch: interrupted; stopping the services")
                return 130
        res = state["result"]
        t_end = time.monotonic() + 10.0  # the last action's messages come from other processes than the result
        while len(history) < res.actions and time.monotonic() < t_end:
            time.sleep(0.05)
        say(f"run ended: {res.stop_reason} after {res.actions} actions")
        if "planner" in roles:
            with lock:
                result = make_result(cfg, history, T_guess, T_true, res.converged, res.stop_reason,
                                     time.monotonic() - t0, cfg.device, spec.seed)
                last = max(state["status"].values(), key=lambda m: m.action, default=None)
            if last is not None and spec.driver == "mujoco":
                result.update(max_contact_force_n=last.max_contact_force_n,
                              max_true_contact_force_n=last.max_true_contact_force_n, sim_time_s=last.sim_time_s)
            result["run_id"], result["services"] = spec.run_id, {n: p.pid for n, p in procs.items()}
            path = os.path.join(spec.out, "result.json")
            with open(path, "w") as f:
                json.dump(result, f, indent=2)
            say(f"error {result['translation_error_m'] * 100:.2f} cm, {result['rotation_error_rad']:.4f} rad; "
                f"wrote {path}")
        return 0 if res.converged or res.stop_reason == "max_actions" else 1
    finally:
        _stop(procs)
        for f in logs:
            f.close()
        node.close()
        if "recorder" in roles:
            say(f"recorded {os.path.join(spec.out, 'run.mcap')}")


def _rerun_view(args, spec: RunSpec, T_true: np.ndarray, T_guess: np.ndarray):
    """A RunView of the run for --rerun (the launcher sees every action's messages), or None."""
    from .cli import rerun_stream

    stream = rerun_stream(getattr(args, "rerun", None), spec.run_id)
    if stream is None:
        return None
    from replay.view import RunView
    from selfcal_core.robot import RobotModel

    view = RunView(stream, RobotModel.load(spec.calibration_config.robot), spec.environment(), T_true)
    view.prior(T_guess)
    return view


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    """SIGTERM to every child, the recorder last (so that it records the others' last words);
    SIGKILL to one that has not ended after STOP_GRACE."""
    _terminate([p for n, p in procs.items() if n != "recorder"])
    _terminate([p for n, p in procs.items() if n == "recorder"])


def _terminate(ps: list[subprocess.Popen]) -> None:
    for p in ps:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    t_end = time.monotonic() + STOP_GRACE
    for p in ps:
        try:
            p.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("launch: pid %d did not stop; killing it", p.pid)
            p.kill()
            p.wait()
