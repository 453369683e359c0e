"""`selfcal service NAME` (one service in this process: what `launch` starts) and `selfcal router`."""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import sys
import threading

from ..stop import stop_on_signals
from ..wire.runspec import RunSpec, UsageError

__all__ = ["add_parser", "ended_within", "exit_now", "run", "run_router"]

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    from .zenoh_args import add_zenoh_args

    p = sub.add_parser("service", help="run one service in this process (what launch starts)")
    p.add_argument("name", help="recorder, driver, contact, estimator, verifier or planner")
    p.add_argument("--spec", required=True, help="the run's spec.json (written by launch)")
    p.add_argument("--run-key", metavar="FILE", help="the run's key (launch makes it): messages without its MAC "
                                                    "are dropped, and this service's carry it")
    add_zenoh_args(p)
    p = sub.add_parser("router", help="a Zenoh router for services on several machines")
    add_zenoh_args(p)


def _zenoh_log() -> None:
    """zenoh's own warnings and errors (a link it closes, a message it cannot push) on this
    process's stdout, the service's log file, without colour codes; RUST_LOG asks for more."""
    import zenoh

    os.environ.setdefault("NO_COLOR", "1")
    zenoh.init_log_from_env_or("warn")


def run(args) -> int:
    from .. import contact, driver, estimator, planner, recorder, verifier
    from ..node import Node
    from ..wire import topics

    runs = {"driver": driver.run, "contact": contact.run, "estimator": estimator.run, "planner": planner.run,
            "verifier": verifier.run, "recorder": recorder.run}
    if args.name not in runs:
        raise UsageError(f"unknown service {args.name!r}: expected one of {', '.join(topics.SERVICES)}")
    from ..wire.session import load_run_key

    spec = RunSpec.load(args.spec)
    run_key = load_run_key(args.run_key) if args.run_key else None
    _zenoh_log()
    node = Node(args.name, spec.run_id, args, run_key=run_key)
    try:
        rc = runs[args.name](node, spec)
    except BaseException:
        if not node.close():
            log.exception("%s: failed", args.name)
            exit_now(1)
        raise
    if not node.close():
        exit_now(rc)
    return rc


@contextlib.contextmanager
def ended_within(seconds: float):
    """A block that must end within `seconds`, else every thread's stack goes to fd 2 and the
    process exits with 1 there (faulthandler's own thread: it needs no GIL, so it ends a main
    thread stuck in C as well as in Python; the children it started get their PDEATHSIG)."""
    if sys.__stderr__ is None:  # (no fd 2 to tell it on)
        yield
        return
    faulthandler.dump_traceback_later(seconds, exit=True, file=sys.__stderr__)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def exit_now(rc: int) -> None:
    """End this process with rc at once, its logs flushed: for a zenoh session that would not
    close (the interpreter's shutdown would wait on it again)."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def run_router(args) -> int:
    """A Zenoh router (a Python session in router mode; there is no zenohd on PyPI)."""
    import zenoh

    from ..wire.session import zenoh_config

    args.mode = "router"
    _zenoh_log()
    session = zenoh.open(zenoh_config(args))
    stopped = threading.Event()
    stop_on_signals(stopped)
    print(f"selfcal router: listening on {', '.join(args.listen or ['tcp/127.0.0.1 (a free port)'])}", flush=True)
    stopped.wait()
    session.close()
    return 0
