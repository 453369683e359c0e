"""`selfcal report`: the errors-vs-actions figure and report.md of a recorded run."""

from __future__ import annotations

import os

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("report", help="errors-vs-actions and trust figures (errors.png, quality.png) and report.md of a recorded run")
    p.add_argument("mcap", help="the run's run.mcap (or a replay.mcap)")
    p.add_argument("--out", help="output folder (default: next to the recording)")


def run(args) -> int:
    from replay import read_recording, write_report

    rec = read_recording(args.mcap)
    for note in rec.notes:
        print(f"note: {args.mcap}: {note}", flush=True)
    png, md = write_report(rec, args.out or os.path.dirname(os.path.abspath(args.mcap)))
    print(f"selfcal report: wrote {png}, {os.path.join(os.path.dirname(png), 'quality.png')} and {md}", flush=True)
    return 0
