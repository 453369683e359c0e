"""`selfcal view`: a recorded run in Rerun."""

from __future__ import annotations

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("view", help="show a recorded run (run.mcap) in Rerun")
    p.add_argument("mcap", help="the run's run.mcap (or a replay.mcap)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="RUN.rrd", help="write a Rerun file")
    g.add_argument("--spawn", action="store_true", help="open a Rerun viewer")
    g.add_argument("--connect", metavar="ADDR", help="stream to a viewer (rerun+http://HOST:9876/proxy)")


def run(args) -> int:
    from replay import read_recording
    from replay.view import open_recording_stream, view_recording

    rec = read_recording(args.mcap)
    for note in rec.notes:
        print(f"note: {args.mcap}: {note}", flush=True)
    stream = open_recording_stream(rec.info.run_id, save=args.save, spawn=args.spawn, connect=args.connect)
    shown = view_recording(rec, stream)
    stream.flush()
    print(f"selfcal view: run {rec.info.run_id}, {shown} actions" + (f"; wrote {args.save}" if args.save else ""),
          flush=True)
    return 0
