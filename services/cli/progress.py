"""Everything the command line prints about a run's progress, in one place."""

from __future__ import annotations

from typing import Callable

__all__ = ["progress_line", "sayer"]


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
