"""The Zenoh flags every service and the launcher take, in the zenoh-python examples' style.
Apart from node.py so that building the command line needs neither zenoh nor the wire format
(`selfcal bench sweep --from PACK.npz` runs where only numpy, warp and trimesh are)."""

from __future__ import annotations

import argparse

__all__ = ["add_zenoh_args"]


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=["peer", "client", "router"], help="zenoh mode (default peer)")
    p.add_argument("--connect", "-e", action="append", metavar="ENDPOINT", help="endpoint to connect to, "
                   "e.g. tcp/192.168.1.10:7447 (repeatable)")
    p.add_argument("--listen", "-l", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file; the flags above override it")
    p.add_argument("--zenoh-credentials", metavar="FILE", help="`user:password` lines (zenoh's dictionary file): each "
                   "service authenticates with the line of its own name")
    p.add_argument("--multicast-scouting", action="store_true",
                   help="find peers by UDP multicast (off by default: endpoints are explicit)")
