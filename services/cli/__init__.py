"""The `selfcal` command line: one module per verb, each with `add_parser(sub)` and `run(args)`.
Building the parser imports no transport, recording or robot library, so that `selfcal bench
sweep --from PACK.npz` runs where only numpy, warp and trimesh are."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys

from ..wire.runspec import UsageError
from . import bench, calibrate, config, export, launch, replay, report, service, sim_robot, verify, view

__all__ = ["build_parser", "main"]

# verb -> its module's run(args)
_VERBS = {"calibrate": calibrate.run, "launch": launch.run, "demo": launch.run, "service": service.run,
          "router": service.run_router, "replay": replay.run, "view": view.run, "report": report.run,
          "bench": bench.run, "config": config.run, "sim-robot": sim_robot.run, "export": export.run,
          "verify": verify.run}


class _Parser(argparse.ArgumentParser):
    """argparse, with a bad argument said in one line (as every other error is) and exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="selfcal", description="Touch-based robot-environment self-calibration",
                                     epilog="`selfcal config show` lists every configuration key, its default and "
                                            "why; any of them can be set with --set KEY=VALUE or a --config TOML file.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)
    for verb in (calibrate, launch, service, sim_robot, verify, replay, bench, report, export, view, config):
        verb.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # `kill -USR1 PID` prints where every thread of a stuck process is (launch asks a child that
    # does not stop for it before killing it: the stacks end up in its log)
    if sys.__stderr__ is not None:  # (fd 2 itself: sys.stderr may be a StringIO when main runs in-process)
        faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)
    # a service logs what it does (launch keeps it in logs/NAME.log); the other commands print progress
    quiet = logging.INFO if args.command in ("service", "router") else logging.WARNING
    # a service's lines carry the wall time: its log is read beside the others' and the recording's
    stamp = "%(asctime)s.%(msecs)03d " if args.command in ("service", "router") else ""
    logging.basicConfig(level=logging.DEBUG if args.verbose else quiet, datefmt="%H:%M:%S",
                        format=stamp + "%(levelname)s %(name)s: %(message)s")
    try:
        return _VERBS[args.command](args)
    except (UsageError, ValueError) as exc:
        print(f"selfcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or folder the command was pointed at
        print(f"selfcal {args.command}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"selfcal {args.command}: interrupted", file=sys.stderr)
        return 130
