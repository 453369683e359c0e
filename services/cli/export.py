"""`selfcal export`: a result.json's calibration as a URDF joint, YAML, a ROS 2 static transform
or JSON with the 4x4 matrix."""

from __future__ import annotations

import json
import os
import sys

from ..wire.runspec import UsageError

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    from selfcal_core.export import FORMATS

    p = sub.add_parser("export", help="a calibration as a URDF fixed joint, YAML, a ROS 2 static transform or JSON")
    p.add_argument("result", help="the run's result.json")
    p.add_argument("--format", choices=FORMATS, default="urdf")
    p.add_argument("--parent", default="world", help="the frame the robot is calibrated in (default: world)")
    p.add_argument("--child", default=None,
                   help="the robot's frame (default: the root link of the run's robot URDF)")
    p.add_argument("--out", default=None, help="write here instead of printing")


def run(args) -> int:
    from selfcal_core.config import ConfigError, from_dict
    from selfcal_core.export import calibration_from_result, export
    from selfcal_core.robot import urdf_root_link

    try:
        with open(args.result) as f:
            result = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"{args.result}: not a readable result.json ({exc})") from None
    child = args.child
    if child is None:
        try:
            child = urdf_root_link(from_dict(result.get("config", {})).robot)
        except (ConfigError, OSError, ValueError) as exc:
            raise UsageError(f"{args.result}: cannot tell the robot's root link ({exc}); give --child") from None
    try:
        text = export(calibration_from_result(result, args.parent, child, os.path.abspath(args.result)), args.format)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for caveat in [line for line in text.splitlines() if "CAUTION:" in line]:
        print(f"selfcal export: {caveat.split('CAUTION: ', 1)[1]}", file=sys.stderr, flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
        print(f"selfcal export: wrote {args.out} ({args.format}, T_{args.parent}_{child})", flush=True)
    else:
        sys.stdout.write(text)
    return 0
