"""Stop rules measured on finished runs: for each rule, the action at which each run would have
stopped and its error there. A run's actions do not depend on when it stops (the planner, the
filter and sigma_t read C, S and V, never the consecutive count), so a run that went on to the
strictest rule holds the exact trajectory of every laxer one: truncating its per-action history
(result.json) is the run that rule would have made.

    python benchmarks/stop_rules.py RUN_DIR [RUN_DIR ...]   # folders holding */result.json

Rules: "k in a row", C and S and V held at k consecutive actions (the paper's is 5, the default
`convergence.consecutive`). A false termination is a stop more than 1 cm or 0.02 rad off the
truth; runs that never stop under a rule count at their last action, as not stopped.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np

from services.cli.bench_runs import FALSE_TERMINATION_M

FALSE_ROT = 0.02  # rad: a stop this far off in rotation counts too (the bench counts translation only)


def stop_at(history: list[dict], k: int) -> int | None:
    """Index of the action at which C, S and V held for the k-th time in a row (the verifier's
    own count, recorded per action), or None."""
    return next((i for i, h in enumerate(history) if h["consecutive"] >= k), None)


def load(dirs: list[str]) -> list[tuple[str, dict]]:
    runs = []
    for d in dirs:
        for path in sorted(glob.glob(os.path.join(d, "**", "result.json"), recursive=True)):
            r = json.load(open(path))
            if r.get("truth") is None or not r.get("history"):
                continue
            hist = [h for h in r["history"] if h.get("translation_error_m") is not None]
            if hist:
                # named with its folder: runs of two benches share names (table-s1)
                name = os.path.join(os.path.basename(os.path.normpath(d)), os.path.relpath(os.path.dirname(path), d))
                runs.append((name, {**r, "history": hist}))
    return runs


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+")
    p.add_argument("--max-k", type=int, default=5)
    args = p.parse_args()
    runs = load(args.dirs)
    if not runs:
        raise SystemExit(f"no result.json with a truth and a history under {args.dirs}")
    # a run whose validation touches decided its stop (validation.check_after) ran to that count
    k_run = {name: (r["config"].get("validation", {}).get("touches") and r["config"]["validation"].get("check_after"))
             or r["config"]["convergence"]["consecutive"] for name, r in runs}
    print(f"{len(runs)} runs; the strictest rule each ran to: {sorted(set(k_run.values()))} in a row\n")
    print("| rule | stopped | actions | translation (cm) | rotation (1e-2 rad) | worst (cm) | false terminations |")
    print("|---|--:|--:|--:|--:|--:|--:|")
    for k in range(1, args.max_k + 1):
        acts, trans, rot, stopped, false = [], [], [], 0, []
        for name, r in runs:
            if k > k_run[name]:
                continue  # its history ends at its own, laxer, stop
            i = stop_at(r["history"], k)
            h = r["history"][-1 if i is None else i]
            acts.append(h["action"])
            trans.append(h["translation_error_m"])
            rot.append(h["rotation_error_rad"])
            if i is not None:
                stopped += 1
                if h["translation_error_m"] > FALSE_TERMINATION_M or h["rotation_error_rad"] > FALSE_ROT:
                    false.append(f"{name} ({100 * h['translation_error_m']:.1f} cm)")
        if not acts:
            continue
        print(f"| {k} in a row | {stopped}/{len(acts)} | {np.mean(acts):.1f} ± {np.std(acts):.1f} | "
              f"{100 * np.mean(trans):.2f} ± {100 * np.std(trans):.2f} | {100 * np.mean(rot):.2f} ± {100 * np.std(rot):.2f} | "
              f"{100 * np.max(trans):.2f} | {len(false)}{': ' + ', '.join(false) if false else ''} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
