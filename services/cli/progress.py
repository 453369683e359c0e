"""Everything the command line prints about a run's progress, in one place."""

from __future__ import annotations

import math
import os
from typing import Callable

__all__ = ["StartupProgress", "progress_line", "quality_lines", "sayer", "summary_lines"]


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
        inconclusive = len(v["checks"]) - v.get("conclusive", len(v["checks"]))
        worst += f"; {inconclusive} inconclusive (aborted or refused without a contact)" if inconclusive else ""
        if v["planned"]:
            lines.append(f"validation: {len(v['checks'])} of {v['planned']} touches{worst} (tolerance "
                         f"{100 * v['tolerance_m']:.2f} cm): {'PASS' if v['passed'] else 'FAIL'}")
        if v.get("earlier_failed"):
            lines.append(f"validation: {len(v['earlier_failed'])} failed checks of earlier estimates (actions "
                         f"{', '.join(str(c['action']) for c in v['earlier_failed'])}); the run went on after each")
    if (result.get("refinement") or {}).get("rejected"):
        lines.append(f"note: the refinement was rejected, the estimate is the filter's: {result['refinement']['rejected']}")
    lines += [f"WARNING: {w}" for w in q["warnings"]]
    return lines


def summary_lines(result: dict, force_limit: float) -> list[str]:
    """The lines that end a run (calibrate, launch): the estimate, the contact forces and robot
    time where the driver measured them, the quality lines, then what a person should know about
    the arm: a peak force within 10% of the limit, actions aborted or refused, robot samples lost on the way to
    the contact service, and in simulation the contact events that were not touches of the object."""
    est = result["estimate"]
    lines = [f"estimate T_world_base xyz {[round(x, 4) for x in est['xyz']]} "
             f"quat_xyzw {[round(x, 4) for x in est['quat_xyzw']]}"]
    measured, true = result.get("max_contact_force_n"), result.get("max_true_contact_force_n")
    if measured is not None:
        robot_time = "" if not result.get("sim_time_s") else (
            f"robot time {result['sim_time_s']:.0f} s ({result['sim_time_s'] / max(1, result['actions']):.1f} s per "
            f"action{_phase_shares(result.get('robot_time_by_phase_s'), result['sim_time_s'])}); ")
        truth = "" if true is None else f", {true:.1f} N true (the simulator's)"
        lines.append(f"{robot_time}largest contact force {measured:.1f} N measured{truth} (limit {force_limit:g} N)")
    lines += quality_lines(result)
    worst = max((f for f in (measured, true) if f is not None), default=0.0)
    if worst >= 0.9 * force_limit:
        lines.append(f"SAFETY: the peak contact force {worst:.1f} N came within 10% of the {force_limit:g} N limit")
    history = result.get("history", [])
    for kind in ("aborted", "refused"):
        hit = [h for h in history if h["status"].startswith(kind)]
        if hit:
            shown = "; ".join(f"{h['action']} ({h['status'][len(kind):].lstrip(': ') or kind})" for h in hit[:3])
            lines.append(f"note: {len(hit)} action{'s' if len(hit) > 1 else ''} {kind}: {shown}"
                         + (f"; and {len(hit) - 3} more" if len(hit) > 3 else ""))
    if result.get("lost_samples"):
        lines.append(f"WARNING: {result['lost_samples']} robot samples never reached the contact service; the events "
                     f"of their actions were made without them (see the contact service's log)")
    if result.get("false_contacts"):
        actions = [h["action"] for h in history if h.get("false_contacts")]
        lines.append(f"note: {result['false_contacts']} contact events off the object at the true pose (not touches of "
                     f"it), in action{'s' if len(actions) > 1 else ''} {', '.join(map(str, actions))}")
    return lines


def _phase_shares(by_phase: dict | None, total: float) -> str:
    """", transit 40%, retract 23%, ...": where the robot time went, the largest share first."""
    if not by_phase or total <= 0:
        return ""
    shares = sorted(((t / total, p) for p, t in by_phase.items() if t / total >= 0.01), reverse=True)
    return "".join(f", {p} {100 * f:.0f}%" for f, p in shares)


class StartupProgress:
    """What the launcher says while its services start: the first time, the estimator and the
    planner build the object's SDF for minutes. `poll(up, now)` says every `period` s which
    services are not up yet, with the last line each logged (logs/<service>.log), and once that
    all are up."""

    def __init__(self, services, log_dir: str, say: Callable[..., None], t0: float, period: float = 15.0):
        self.services, self.log_dir, self.say, self.t0, self.period = list(services), log_dir, say, t0, period
        self._said = t0
        self.done = False

    def poll(self, up: set[str], now: float) -> None:
        if self.done:
            return
        waiting = [s for s in self.services if s not in up]
        if not waiting:
            self.done = True
            self.say(f"all services up after {now - self.t0:.0f} s")
        elif now - self._said >= self.period:
            self._said = now
            self.say(f"waiting for {', '.join(waiting)} ({now - self.t0:.0f} s): " + "; ".join(
                f"{s}: {self._last_line(s)}" for s in waiting))

    def _last_line(self, service: str) -> str:
        try:
            with open(os.path.join(self.log_dir, f"{service}.log"), "rb") as f:
                f.seek(max(0, os.fstat(f.fileno()).st_size - 4096))
                lines = [ln.strip() for ln in f.read().decode("utf-8", "replace").splitlines() if ln.strip()]
        except OSError:
            lines = []
        return lines[-1][:160] if lines else "nothing logged yet"
