"""`selfcal bench accuracy`: the paper's Table II -- every object x seed as its own `selfcal
calibrate` process (spread over --jobs), each run's result.json and run.mcap kept under
DIR/<object>-s<seed>/, an interrupted bench resumed where it stopped, then DIR/results.json (every
run) and DIR/table.md (per object mean +- std, with the paper's row beside ours).

`selfcal bench sweep`: the paper's Fig. 5 and Table I -- one parameter over its values, each run
of an accuracy bench re-estimated from its recording (`selfcal replay --set`, one process per
replay), then DIR/results.json, DIR/sweep.md and DIR/<param>.png (final translation error per
object and over all, mean +- std)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np

__all__ = ["PAPER", "PAPER_ALL", "PAPER_TABLE_I", "SWEEPS", "Pack", "accuracy", "pack_replay", "summarize", "sweep",
           "sweep_markdown", "table_markdown", "write_pack"]

# Table II of the paper (Gazebo simulation): mean, std
PAPER = {
    "table": {"translation_cm": (0.51, 0.17), "rotation_1e2rad": (0.75, 0.69), "actions": (21.8, 5.8),
              "contacts_per_action": (6.0, 3.0)},
    "shelf": {"translation_cm": (0.53, 0.23), "rotation_1e2rad": (0.50, 0.20), "actions": (30.5, 8.3),
              "contacts_per_action": (5.3, 2.9)},
}
# the paper's mean over all five objects at a 2 mm SDF (Fig. 5 a)
PAPER_ALL = {"translation_cm": (0.53, 0.22)}
# Table I of the paper: particle evaluation time (s) per update for L end-effector points, mean, std
PAPER_TABLE_I = {60: (2.7, 0.3), 100: (2.9, 0.1), 600: (5.5, 0.2), 1000: (7.8, 0.8), 2000: (12.4, 0.9)}
# the paper's sweeps (Fig. 5 a-c): name -> (config key, its values, axis label, log axis)
SWEEPS = {
    "sdf_resolution": ("sdf.resolution", [0.002, 0.003, 0.005, 0.01, 0.02], "SDF resolution (m)", True),
    "ee_points": ("robot.ee_points", [60, 100, 600, 1000, 2000], "end-effector points L", True),
    "sigma_p": ("filter.sigma_p", [0.001, 0.002, 0.005, 0.01, 0.02], "sigma_P (m)", True),
}
FALSE_TERMINATION_M = 0.01  # converged by its own criteria but further off than this


def _cli(args: list[str], out: str) -> dict:
    """One `selfcal ARGS --out OUT` process; its result.json, or a failure record."""
    os.makedirs(out, exist_ok=True)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "services.cli", *args, "--out", out, "--quiet"], capture_output=True,
                       text=True)
    path = os.path.join(out, "result.json")
    if p.returncode in (0, 3) and os.path.isfile(path):  # converged, or ran to its end without
        with open(path) as f:
            return json.load(f)
    with open(os.path.join(out, "failed.log"), "w") as f:  # kept for a look; the bench goes on
        f.write(p.stdout + p.stderr)
    reason = None  # a run that ended on a fault still wrote its result.json, saying why
    if os.path.isfile(path):
        with open(path) as f:
            reason = json.load(f).get("stop_reason")
    return {"failed": True, "error": reason or (p.stderr.strip().splitlines() or ["no output"])[-1],
            "wall_time_s": time.monotonic() - t0}


def _run(obj: str, seed: int, driver: str, sets: list[str], out: str) -> dict:
    """One calibration (result.json and run.mcap in out)."""
    return _cli(["calibrate", "--object", obj, "--seed", str(seed), "--driver", driver]
                + [a for s in sets for a in ("--set", s)], out)


def _replay(mcap: str, key: str, value, device: str | None, out: str) -> dict:
    """One re-estimation of a recorded run with key = value: the filter's estimate, as the
    paper's sweeps (Fig. 5) measure it and a pack's re-estimation (no exact mesh) can."""
    return _cli(["replay", mcap, "--set", "refine.enabled=false", "--set", f"{key}={value}"]
                + (["--device", device] if device else []), out)


def _spread(tasks: dict, work, jobs: int, say, line) -> dict:
    """Run work(*task) for each task over `jobs` threads (each runs a process), reporting each end
    with its ETA; returns task key -> result."""
    done, t0 = {}, time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(work, *args): key for key, args in tasks.items()}
        for i, fut in enumerate(concurrent.futures.as_completed(futures), 1):
            key = futures[fut]
            done[key] = fut.result()
            eta = (time.monotonic() - t0) / i * (len(tasks) - i)
            say(f"{line(key, done[key], i)}  (ETA {eta / 60:.1f} min)")
    return done


def _outcome(res: dict) -> str:
    if res.get("failed"):
        return f"failed: {res['error']}"
    return (f"{'converged' if res['converged'] else res['stop_reason']} after {res['actions']} actions, "
            f"{res['translation_error_m'] * 100:.2f} cm {res['rotation_error_rad']:.4f} rad")


def _load_done(folders: dict) -> dict:
    """Resume: a run whose folder holds its result.json is done."""
    results = {}
    for key, folder in folders.items():
        path = os.path.join(folder, "result.json")
        if os.path.isfile(path):
            with open(path) as f:
                results[key] = json.load(f)
    return results


def accuracy(objects: list[str], seeds: int, driver: str, sets: list[str], jobs: int, out: str, say) -> dict:
    """Run what is missing, then write results.json and table.md; returns the summary."""
    if seeds < 1 or jobs < 1:
        raise ValueError(f"--seeds {seeds} --jobs {jobs}: expected both >= 1")
    os.makedirs(out, exist_ok=True)
    runs = [(o, s) for o in objects for s in range(1, seeds + 1)]
    folder = {r: os.path.join(out, f"{r[0]}-s{r[1]}") for r in runs}
    results = _load_done(folder)
    todo = {r: (r[0], r[1], driver, sets, folder[r]) for r in runs if r not in results}
    say(f"selfcal bench accuracy: {len(runs)} runs ({', '.join(objects)} x {seeds} seeds, {driver}), "
        f"{len(runs) - len(todo)} done before, {jobs} at a time")
    before = len(runs) - len(todo)
    results.update(_spread(todo, _run, jobs, say,
                           lambda r, res, i: f"[{before + i}/{len(runs)}] {r[0]} seed {r[1]}: {_outcome(res)}"))
    summary = summarize(objects, results)
    overall = summarize(["all"], {("all", k): r for k, r in results.items()})["all"]
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump({"driver": driver, "seeds": seeds, "set": sets, "summary": summary, "all_objects": overall,
                   "runs": [{"object": o, "seed": s, **results[(o, s)]} for o, s in runs]}, f, indent=1)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table_markdown(summary, driver, seeds, sets, overall))
    say(f"wrote {os.path.join(out, 'results.json')} and {os.path.join(out, 'table.md')}")
    return summary


def _mean_std(values) -> list[float] | None:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    return None if len(v) == 0 else [float(v.mean()), float(v.std())]


def _phase_means(per_run: list[dict | None]) -> dict | None:
    if not per_run or any(p is None for p in per_run):
        return None
    return {k: float(np.mean([p.get(k, 0.0) for p in per_run])) for k in per_run[0] if any(p.get(k) for p in per_run)}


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
            # the arm's time (a simulator's clock) and the truth's largest contact force, where known
            "robot_time_s": _mean_std(r.get("sim_time_s") for r in ok),
            "max_true_force_n": max((r["max_true_contact_force_n"] for r in ok
                                     if r.get("max_true_contact_force_n") is not None), default=None),
            # where the arm's time went, mean per run (s), where the driver kept it
            "robot_time_by_phase_s": _phase_means([r.get("robot_time_by_phase_s") for r in ok]),
            # contact events off the object at the true pose (quality.FALSE_CONTACT_M), all runs together
            "false_contacts": None if any(r.get("false_contacts") is None for r in ok) or not ok
            else sum(r["false_contacts"] for r in ok),
        }
    return out


def table_markdown(summary: dict, driver: str, seeds: int, sets: list[str], overall: dict | None = None) -> str:
    def ms(v, digits=2):
        return "-" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"

    lines = [f"Driver {driver}, {seeds} seeds per object" + (f", --set {' '.join(sets)}" if sets else ""), "",
             "| object | runs | converged | false terminations | translation (cm) | rotation (1e-2 rad) | actions "
             "| contacts/action | wall (s) | robot time (s) | true peak (N) | false contacts |",
             "|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]
    rows = list(summary.items()) + ([("all objects", overall)] if overall and len(summary) > 1 else [])
    for o, s in rows:
        lines.append(f"| {o} | {s['runs']} | {100 * s['convergence_rate']:.0f}% | {s['false_terminations']} | "
                     f"{ms(s['translation_cm'])} | {ms(s['rotation_1e2rad'])} | {ms(s['actions'], 1)} | "
                     f"{ms(s['contacts_per_action'], 1)} | {ms(s['wall_time_s'], 0)} | {ms(s.get('robot_time_s'), 0)} | "
                     f"{'-' if s.get('max_true_force_n') is None else format(s['max_true_force_n'], '.1f')} | "
                     f"{'-' if s.get('false_contacts') is None else s['false_contacts']} |")
        if o in PAPER:
            p = PAPER[o]
            lines.append(f"| {o} (paper, Gazebo) | | | | {ms(p['translation_cm'])} | {ms(p['rotation_1e2rad'])} | "
                         f"{ms(p['actions'], 1)} | {ms(p['contacts_per_action'], 1)} | | | | |")
        elif o == "all objects" and len(summary) == 5:  # the paper's figure is over its five objects
            lines.append(f"| all objects (paper, Gazebo) | | | | {ms(PAPER_ALL['translation_cm'])} | | | | | | | |")
    phases = [(o, s["robot_time_by_phase_s"]) for o, s in rows if s.get("robot_time_by_phase_s")]
    if phases:
        lines += ["", "Robot time by phase, mean per run (s, and its share):", ""]
        for o, p in phases:
            total = sum(p.values()) or 1.0
            lines.append(f"- {o}: " + ", ".join(f"{k} {v:.0f} ({100 * v / total:.0f}%)" for k, v in p.items()))
    return "\n".join(lines) + "\n"


def sweep(param: str, values: list, source: str, objects: list[str], seeds: int, jobs: int, out: str,
          device: str | None, say) -> dict:
    """Re-estimate every recorded run of the accuracy bench in `source` with `param` at each
    value (missing replays only), then write results.json, sweep.md and <param>.png."""
    if seeds < 1 or jobs < 1:
        raise ValueError(f"--seeds {seeds} --jobs {jobs}: expected both >= 1")
    key = SWEEPS[param][0] if param in SWEEPS else param
    runs = [(o, s) for o in objects for s in range(1, seeds + 1)]
    folder = {(v, o, s): os.path.join(out, f"{param}={v}", f"{o}-s{s}") for v in values for o, s in runs}
    if source.endswith(".npz"):  # in this process, one replay after the other on the one device
        pack = Pack(source)
        index = {(r["object"], r["seed"]): i for i, r in enumerate(pack.runs)}
        missing = [f"{o} seed {s}" for o, s in runs if (o, s) not in index]

        def work(v, o, s, where):
            try:
                res = pack_replay(pack, index[(o, s)], key, v, device)
            except Exception as exc:  # noqa: BLE001 -- one failed replay is reported, the sweep goes on
                return {"failed": True, "error": f"{type(exc).__name__}: {exc}", "wall_time_s": 0.0}
            os.makedirs(where, exist_ok=True)
            with open(os.path.join(where, "result.json"), "w") as f:
                json.dump(res, f)
            return res

        jobs, tasks = 1, {k: (*k, f) for k, f in folder.items()}
    else:
        mcap = {r: os.path.join(source, f"{r[0]}-s{r[1]}", "run.mcap") for r in runs}
        missing = [m for m in mcap.values() if not os.path.isfile(m)]
        work, tasks = _replay, {k: (mcap[k[1:]], key, k[0], device, f) for k, f in folder.items()}
    if missing:
        raise ValueError(f"--from {source}: no recording of {missing[0]} (a `selfcal bench accuracy` with these "
                         f"objects and seeds records them)")
    os.makedirs(out, exist_ok=True)
    results = _load_done(folder)
    todo = {k: a for k, a in tasks.items() if k not in results}
    before = len(folder) - len(todo)
    say(f"selfcal bench sweep: {key} = {', '.join(map(str, values))} over {len(runs)} recorded runs "
        f"({', '.join(objects)} x {seeds} seeds from {source}): {len(folder)} replays, {before} done before, "
        f"{jobs} at a time")
    results.update(_spread(todo, work, jobs, say, lambda k, res, i: (
        f"[{before + i}/{len(folder)}] {param}={k[0]} {k[1]} seed {k[2]}: {_outcome(res)}")))
    summary = summarize_sweep(values, objects, results)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump({"param": param, "key": key, "values": values, "source": os.path.abspath(source), "summary": summary,
                   "runs": [{"value": v, "object": o, "seed": s, **results[(v, o, s)]} for v, o, s in folder]},
                  f, indent=1)
    with open(os.path.join(out, "sweep.md"), "w") as f:
        f.write(sweep_markdown(param, key, summary, objects, seeds))
    png = os.path.join(out, f"{param}.png")
    try:
        plot_sweep(param, key, summary, png)
    except ImportError:  # a GPU box with numpy and warp alone: the same command where matplotlib is plots
        png = "no plot (no matplotlib here: the same command elsewhere resumes and plots)"
    say(f"wrote {os.path.join(out, 'results.json')}, {os.path.join(out, 'sweep.md')} and {png}")
    return summary


def summarize_sweep(values: list, objects: list[str], results: dict) -> list[dict]:
    """Per value: final translation error (cm) per object and over all, convergence, and the
    wall time of one update (s, over every action of every replay)."""
    out = []
    for v in values:
        rs = {o: [r for (vv, oo, _), r in results.items() if vv == v and oo == o and not r.get("failed")]
              for o in objects}
        every = [r for o in objects for r in rs[o]]
        out.append({
            "value": v,
            "objects": {o: {"translation_cm": _mean_std(100 * r["translation_error_m"] for r in rs[o]),
                            "converged": sum(r["converged"] for r in rs[o]), "runs": len(rs[o])} for o in objects},
            "all": _mean_std(100 * r["translation_error_m"] for r in every),
            "failed": sum(1 for (vv, _, _), r in results.items() if vv == v and r.get("failed")),
            "update_time_s": _mean_std(h["wall_time_s"] for r in every for h in r["history"]),
        })
    return out


def plot_sweep(param: str, key: str, summary: list[dict], path: str) -> None:
    """Fig. 5 style: final translation error vs the parameter, one line per object, mean +- std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    values = [s["value"] for s in summary]
    label, log_x = SWEEPS[param][2:] if param in SWEEPS else (key, False)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for o in summary[0]["objects"]:
        ms = [s["objects"][o]["translation_cm"] or [np.nan, 0.0] for s in summary]
        ax.errorbar(values, [m[0] for m in ms], yerr=[m[1] for m in ms], marker="o", capsize=3, label=o, alpha=0.8)
    ms = [s["all"] or [np.nan, 0.0] for s in summary]
    ax.errorbar(values, [m[0] for m in ms], yerr=[m[1] for m in ms], marker="s", capsize=4, color="black", lw=2.5,
                label="all objects")
    if log_x:
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # the values are the ticks
    ax.set_xticks(values)
    ax.set_xticklabels([f"{v:g}" for v in values])
    ax.set_xlabel(label)
    ax.set_ylabel("final translation error (cm)")
    ax.set_title(f"{key}: recorded runs re-estimated (mean ± std)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def sweep_markdown(param: str, key: str, summary: list[dict], objects: list[str], seeds: int) -> str:
    def ms(v, digits=2):
        return "-" if v is None else f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"

    lines = [f"`{key}` over the recorded runs ({', '.join(objects)} x {seeds} seeds): final translation error "
             "(cm), mean ± std; each recorded run re-estimated from its contact events (the actions stay those "
             "chosen under the recorded parameters).", "",
             "| " + key + " | " + " | ".join(objects) + " | all objects | converged | update (s) |",
             "|---|" + "--:|" * (len(objects) + 3)]
    for s in summary:
        conv = sum(s["objects"][o]["converged"] for o in objects)
        runs = sum(s["objects"][o]["runs"] for o in objects)
        lines.append(f"| {s['value']:g} | " + " | ".join(ms(s["objects"][o]["translation_cm"]) for o in objects)
                     + f" | {ms(s['all'])} | {conv}/{runs} | {ms(s['update_time_s'], 3)} |")
    if param == "ee_points":
        lines += ["", "Update time per L against the paper's particle evaluation (Table I, s):", "",
                  "| L | ours (s) | paper (s) |", "|--:|--:|--:|"]
        for s in summary:
            p = PAPER_TABLE_I.get(int(s["value"]))
            lines.append(f"| {s['value']:g} | {ms(s['update_time_s'], 3)} | {ms(p, 1) if p else '-'} |")
    return "\n".join(lines) + "\n"


# A sweep pack: what re-estimating the recorded runs needs, without the robot model, mesh
# building or recording libraries -- the events' Gamma(q_j), the object meshes, P^e per L --, so
# that the sweep runs on a GPU machine that has numpy, warp and trimesh only.
PACK_POINTS = (60, 100, 600, 1000, 2000)


def write_pack(source: str, objects: list[str], seeds: int, path: str, say) -> None:
    from selfcal_core.calibrate import reach_radius
    from selfcal_core.config import from_dict
    from selfcal_core.robot import RobotModel
    from selfcal_core.scene import load_scene

    from ..wire import codec
    from ..wire.mcap import read_recording

    arrays, runs, robots = {}, [], {}
    for o in objects:
        env = load_scene(o).env
        arrays[f"mesh/{o}/vertices"], arrays[f"mesh/{o}/faces"] = env.mesh.vertices, env.mesh.faces
        for s in range(1, seeds + 1):
            mcap = os.path.join(source, f"{o}-s{s}", "run.mcap")
            if not os.path.isfile(mcap):
                raise ValueError(f"--from {source}: no recording {mcap}")
            rec = read_recording(mcap)
            key = json.dumps(rec.config["robot"], sort_keys=True)
            if key not in robots:
                robots[key] = RobotModel.load(from_dict(rec.config).robot)
            robot, i = robots[key], len(runs)
            actions = []
            for k in sorted(rec.events):
                ev = codec.decode_events(rec.events[k], robot.nq)
                arrays[f"run{i}/G{k}"] = robot.fk(ev.q) if ev.count else np.zeros((0, 7))
                arrays[f"run{i}/c{k}"] = np.asarray(ev.contact, dtype=np.int32)
                actions.append([k, str(ev.outcome)])
            runs.append({"object": o, "seed": s, "config": rec.config, "actions": actions,
                         "T_world_base_guess": codec.decode_pose(rec.info.T_world_base_guess).tolist(),
                         "T_world_base_true": rec.T_world_base_true.tolist(), "reach": reach_radius(robot)})
            say(f"packed {mcap}: {len(actions)} actions")
    base = next(iter(robots.values())).config
    for L in PACK_POINTS:
        # the whole cloud, clusters and bounding sphere as the live run had them: re-deriving
        # them from the float32 points moves the sphere by ~1e-8 m, and with it the far-contact
        # likelihoods, so the re-estimates would not be the recordings' bit for bit
        cloud = RobotModel.load(dataclasses.replace(base, ee_points=L)).cloud
        for f in dataclasses.fields(cloud):
            arrays[f"cloud/{L}/{f.name}"] = np.asarray(getattr(cloud, f.name))
    arrays["runs"] = np.frombuffer(json.dumps(runs).encode(), dtype=np.uint8)
    np.savez_compressed(path, **arrays)
    say(f"wrote {path} ({os.path.getsize(path) / 1e6:.1f} MB): {len(runs)} runs, P^e for L = "
        f"{', '.join(map(str, PACK_POINTS))}")


class Pack:
    def __init__(self, path: str):
        self.path = path
        self.data = np.load(path)
        self.runs = json.loads(self.data["runs"].tobytes())
        self._envs = {}

    def environment(self, obj: str):
        import trimesh

        from selfcal_core.environment import Environment

        if obj not in self._envs:
            mesh = trimesh.Trimesh(self.data[f"mesh/{obj}/vertices"], self.data[f"mesh/{obj}/faces"], process=False)
            self._envs[obj] = Environment(mesh, obj)
        return self._envs[obj]

    def cloud(self, points: int):
        from selfcal_core.cloud import EndEffectorCloud

        if f"cloud/{points}/points" not in self.data:
            if f"cloud/{points}" in self.data:
                raise ValueError(f"{self.path}: a pack of an older selfcal (P^e without its clusters); "
                                 "make it again with `selfcal bench sweep --pack`")
            held = ", ".join(map(str, PACK_POINTS))
            raise ValueError(f"robot.ee_points = {points}: the pack holds P^e for L = {held}")
        fields = {f.name: self.data[f"cloud/{points}/{f.name}"] for f in dataclasses.fields(EndEffectorCloud)}
        return EndEffectorCloud(**{k: (float(v) if v.ndim == 0 else v) for k, v in fields.items()})


def pack_replay(pack: Pack, i: int, key: str, value, device: str | None) -> dict:
    """Re-estimate packed run i with key = value: `selfcal replay --set` without the robot model
    (the events' Gamma(q_j) come from the pack). Returns its result.json."""
    from selfcal_core.calibrate import EstimationLoop, Setup, make_result, sdf_region
    from selfcal_core.types import Outcome
    from selfcal_core.config import from_dict
    from selfcal_core.environment import build_sdf
    from selfcal_core.particle_filter import FilterModel, resolve_device

    run = pack.runs[i]
    overrides = {key: value, **({"device": device} if device else {})}
    cfg = from_dict(run["config"]).replace(**overrides)
    dev = resolve_device(cfg.device)
    T_guess, T_true = np.array(run["T_world_base_guess"]), np.array(run["T_world_base_true"])
    t0 = time.perf_counter()
    env = pack.environment(run["object"])
    sdf = None if cfg.sdf.exact else build_sdf(env, cfg.sdf, dev, sdf_region(cfg, run["reach"], T_guess))
    model = FilterModel(sdf, pack.cloud(cfg.robot.ee_points), cfg.filter, dev, env=env)
    loop = EstimationLoop(Setup.estimation_only(cfg, env, sdf, model, dev, run["reach"]), T_guess, run["seed"], T_true)
    for k, status in run["actions"]:
        loop.update(k, -1, Outcome.parse(status), pack.data[f"run{i}/G{k}"], pack.data[f"run{i}/c{k}"])
        if loop.converged:
            break
    return make_result(cfg, loop.records, T_guess, T_true, loop.converged,
                       "converged" if loop.converged else "recording ended",
                       time.perf_counter() - t0, dev, run["seed"])
