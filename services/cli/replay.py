"""`selfcal replay`: a recorded run's events through the estimator and verifier again, or the
recording back onto Zenoh (`--republish`)."""

from __future__ import annotations

import datetime
import json
import os

from .common import add_rerun_arg, parse_set, rerun_stream
from .progress import progress_line, quality_lines, sayer

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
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
    add_rerun_arg(p)
    add_zenoh_args(p)


def run(args) -> int:
    from replay import SELECTION_SECTIONS, read_recording, replay, republish, result_json, write_mcap

    rec = read_recording(args.mcap)
    say = sayer(args.quiet)
    for note in rec.notes:
        say(f"note: {args.mcap}: {note}")
    if args.republish:
        sent = republish(rec, args, args.run_id, args.rate)
        say(f"republished {sent} messages of run {rec.info.run_id} as {args.run_id or rec.info.run_id}")
        return 0
    overrides = parse_set(args.set)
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
    for line in quality_lines(result):
        say(line)
    if r.difference is None and r.compared < len(r.records):
        say(f"identical to the recording over the {r.compared} actions it holds whole (it ends before the "
            f"Estimate or Verdict of action {r.compared + 1})")
    elif r.difference is None:
        say("identical to the recording: every Estimate and Verdict bit for bit")
    else:
        say(f"differs from the recording, first at {r.difference}")
    say(f"wrote {os.path.join(out, 'result.json')} and {os.path.join(out, 'replay.mcap')}")
    return 0 if overrides or r.difference is None else 1
