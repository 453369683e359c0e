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
    g.add_argument("--serve", action="store_true",
                   help="serve Rerun's web viewer (no display needed; open the printed URL; it listens on every "
                        "interface); Ctrl-C ends it")
    p.add_argument("--web-port", type=int, default=9090, help="the web viewer's port with --serve (default 9090)")


def run(args) -> int:
    import signal
    import sys
    import time

    from replay import read_recording
    from replay.view import no_display, open_recording_stream, serve_web_viewer, view_recording

    why = no_display() if args.spawn else None
    if why:  # the spawned viewer would die and the stream time out in a traceback
        print(f"selfcal view: --spawn: {why}; use --serve for Rerun's web viewer (open its URL in a browser), "
              f"or --save RUN.rrd", file=sys.stderr, flush=True)
        return 2
    if args.serve and not _port_free(args.web_port):
        print(f"selfcal view: --web-port {args.web_port}: the port is in use; give a free one", file=sys.stderr,
              flush=True)
        return 2
    rec = read_recording(args.mcap)
    for note in rec.notes:
        print(f"note: {args.mcap}: {note}", flush=True)
    stream = open_recording_stream(rec.info.run_id, save=args.save, spawn=args.spawn, connect=args.connect,
                                   serve=args.serve)
    shown = view_recording(rec, stream)
    stream.flush()
    print(f"selfcal view: run {rec.info.run_id}, {shown} actions" + (f"; wrote {args.save}" if args.save else ""),
          flush=True)
    if args.serve:
        url = serve_web_viewer(stream, args.web_port)
        # the viewer's servers take SIGINT for themselves: Ctrl-C and SIGTERM end this process here
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        print(f"selfcal view: the web viewer is at {url} (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            print("selfcal view: stopped", flush=True)
    return 0


def _port_free(port: int) -> bool:
    """Whether the web viewer can listen on `port` (it binds every interface)."""
    import socket

    with socket.socket() as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True
