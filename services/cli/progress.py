"""Everything the command line prints about a run's progress, in one place."""

from __future__ import annotations

import math
from typing import Callable

__all__ = ["progress_line", "quality_lines", "sayer"]


def sayer(quiet: bool) -> Callable[..., None]:
    """print, flushed (progress reaches a pipe at once), or nothing with --quiet."""
    return (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))


def progress_line(r, consecutive: int) -> str:
    """One action's line (calibrate, launch, replay) from its ActionRecord."""
    v = r.verdict
    error = "" if r.translation_error_m is None else (
        f"  error {r.translation_error_m * 100:5.2f} cm {r.rotation_error_rad:.4f} rad")
    return (f"action {r.action:3d}  {str(r.outcome):<12.40s} events {r.events:2d} ({r.contacts} contact)  "
            f"sigma x{r.sigma_scale:.2f}  C{int(v.confident)} S{int(v.stable)} V{int(v.consistent)} "
            f"[{v.consecutive}/{consecutive}]{error}  ({r.wall_time_s:.1f} s)")


def quality_lines(result: dict) -> list[str]:
    """The lines about how far result.json's estimate can be trusted (its "quality"): 1-sigma
    per axis, the contacts' residuals, and each warning. Centimetres and degrees."""
    q = result.get("quality")
    if q is None:
        return []
    s = q["std"]
    r = q["residuals"]
    lines = [f"1-sigma x {100 * s[0]:.2f} y {100 * s[1]:.2f} z {100 * s[2]:.2f} cm, roll {math.degrees(s[3]):.2f} "
             f"pitch {math.degrees(s[4]):.2f} yaw {math.degrees(s[5]):.2f} deg",
             f"residuals of {r['contacts']} contacts on the mesh: RMS {100 * r['rms_m']:.2f} cm, "
             f"max {100 * r['max_abs_m']:.2f} cm, mean {100 * r['mean_m']:+.2f} cm"]
    v = result.get("validation")
    if v is not None:
        worst = "" if v["max_abs_error_m"] is None else f", largest offset {100 * v['max_abs_error_m']:.2f} cm"
        lines.append(f"validation: {len(v['checks'])} of {v['planned']} touches{worst} (tolerance "
                     f"{100 * v['tolerance_m']:.2f} cm): {'PASS' if v['passed'] else 'FAIL'}")
    lines += [f"WARNING: {w}" for w in q["warnings"]]
    return lines
