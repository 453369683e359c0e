"""`selfcal bench accuracy`: the paper's Table II -- every object x seed as its own `selfcal
calibrate` process (spread over --jobs), each run's result.json kept under DIR/<object>-s<seed>/,
an interrupted bench resumed where it stopped, then DIR/results.json (every run) and
DIR/table.md (per object mean +- std, with the paper's row beside ours)."""

from __future__ import annotations

import concurrent.futures
import json
import os
import subprocess
import sys
import time

import numpy as np

__all__ = ["PAPER", "accuracy", "summarize", "table_markdown"]

# Table II of the paper (Gazebo simulation): mean, std
PAPER = {
    "table": {"translation_cm": (0.51, 0.17), "rotation_1e2rad": (0.75, 0.69), "actions": (21.8, 5.8),
              "contacts_per_action": (6.0, 3.0)},
    "shelf": {"translation_cm": (0.53, 0.23), "rotation_1e2rad": (0.50, 0.20), "actions": (30.5, 8.3),
              "contacts_per_action": (5.3, 2.9)},
}
FALSE_TERMINATION_M = 0.01  # converged by its own criteria but further off than this


def _run(obj: str, seed: int, driver: str, sets: list[str], out: str) -> dict:
    """One calibration as its own process; its result.json, or a failure record."""
    cmd = [sys.executable, "-m", "services.cli", "calibrate", "--object", obj, "--seed", str(seed), "--driver", driver,
           "--out", out, "--quiet"] + [a for s in sets for a in ("--set", s)]
    os.makedirs(out, exist_ok=True)
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True)
    path = os.path.join(out, "result.json")
    if p.returncode == 0 and os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    with open(os.path.join(out, "failed.log"), "w") as f:  # kept for a look; the bench goes on
        f.write(p.stdout + p.stderr)
    return {"failed": True, "error": (p.stderr.strip().splitlines() or ["no output"])[-1],
            "wall_time_s": time.monotonic() - t0}


def accuracy(objects: list[str], seeds: int, driver: str, sets: list[str], jobs: int, out: str, say) -> dict:
    """Run what is missing, then write results.json and table.md; returns the summary."""
    if seeds < 1 or jobs < 1:
        raise ValueError(f"--seeds {seeds} --jobs {jobs}: expected both >= 1")
    os.makedirs(out, exist_ok=True)
    runs = [(o, s) for o in objects for s in range(1, seeds + 1)]
    folder = {r: os.path.join(out, f"{r[0]}-s{r[1]}") for r in runs}
    results = {}
    for r in runs:  # resume: a run with its result.json is done
        path = os.path.join(folder[r], "result.json")
        if os.path.isfile(path):
            with open(path) as f:
                results[r] = json.load(f)
    todo = [r for r in runs if r not in results]
    say(f"selfcal bench accuracy: {len(runs)} runs ({', '.join(objects)} x {seeds} seeds, {driver}), "
        f"{len(runs) - len(todo)} done before, {jobs} at a time")
    t0 = time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_run, o, s, driver, sets, folder[(o, s)]): (o, s) for o, s in todo}
        for i, fut in enumerate(concurrent.futures.as_completed(futures), 1):
            r = futures[fut]
            results[r] = res = fut.result()
            eta = (time.monotonic() - t0) / i * (len(todo) - i)
            what = (f"failed: {res['error']}" if res.get("failed") else
                    f"{'converged' if res['converged'] else res['stop_reason']} after {res['actions']} actions, "
                    f"{res['translation_error_m'] * 100:.2f} cm {res['rotation_error_rad']:.4f} rad")
            say(f"[{len(runs) - len(todo) + i}/{len(runs)}] {r[0]} seed {r[1]}: {what}  (ETA {eta / 60:.1f} min)")
    summary = summarize(objects, results)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump({"driver": driver, "seeds": seeds, "set": sets, "summary": summary,
                   "runs": [{"object": o, "seed": s, **results[(o, s)]} for o, s in runs]}, f, indent=1)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table_markdown(summary, driver, seeds, sets))
    say(f"wrote {os.path.join(out, 'results.json')} and {os.path.join(out, 'table.md')}")
    return summary


def _mean_std(values) -> list[float] | None:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    return None if len(v) == 0 else [float(v.mean()), float(v.std())]


def summarize(objects: list[str], results: dict) -> dict:
    out = {}
    for o in objects:
        rs = [r for (obj, _), r in results.items() if obj == o]
        ok = [r for r in rs if not r.get("failed")]
        conv = [r for r in ok if r["converged"]]
        out[o] = {
            "runs": len(rs), "failed": len(rs) - len(ok),
            "convergence_rate": len(conv) / len(rs) if rs else 0.0,
            "false_terminations": sum(1 for r in conv if r["translation_error_m"] > FALSE_TERMINATION_M),
            "translation_cm": _mean_std(100 * r["translation_error_m"] for r in ok),
            "rotation_1e2rad": _mean_std(100 * r["rotation_error_rad"] for r in ok),
            "actions": _mean_std(r["actions"] for r in ok),
            "contacts_per_action": _mean_std(r["contacts_per_action"] for r in ok),
            "wall_time_s": _mean_std(r["wall_time_s"] for r in ok),
        }
    return out


def table_markdown(summary: dict, driver: str, seeds: int, sets: list[str]) -> str:
    def ms(v, digits=2):
        return "-" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"

    lines = [f"Driver {driver}, {seeds} seeds per object" + (f", --set {' '.join(sets)}" if sets else ""), "",
             "| object | runs | converged | false terminations | translation (cm) | rotation (1e-2 rad) | actions "
             "| contacts/action | wall (s) |", "|---|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for o, s in summary.items():
        lines.append(f"| {o} | {s['runs']} | {100 * s['convergence_rate']:.0f}% | {s['false_terminations']} | "
                     f"{ms(s['translation_cm'])} | {ms(s['rotation_1e2rad'])} | {ms(s['actions'], 1)} | "
                     f"{ms(s['contacts_per_action'], 1)} | {ms(s['wall_time_s'], 0)} |")
        if o in PAPER:
            p = PAPER[o]
            lines.append(f"| {o} (paper, Gazebo) | | | | {ms(p['translation_cm'])} | {ms(p['rotation_1e2rad'])} | "
                         f"{ms(p['actions'], 1)} | {ms(p['contacts_per_action'], 1)} | |")
    return "\n".join(lines) + "\n"
