"""`selfcal report RUN.mcap`: a figure like Fig. 6a of the paper -- the estimate's translation and
rotation error against the number of actions (the initial guess's at action 0), with the actions
the verifier judged confident, stable and consistent marked -- a figure of how far the result can
be trusted without a truth (the 1-sigma per axis over the actions against the convergence
thresholds, the histogram of the contacts' residuals), and a markdown summary with the verdict on
top and the arm's time by action and phase, next to the run. Centimetres and degrees throughout."""

from __future__ import annotations

import os

import numpy as np

from selfcal_core import se3
from selfcal_core.calibrate import pose_errors
from selfcal_core.contact import PHASES
from selfcal_core.types import STATE_QUANTA
from services.wire import codec
from services.wire.proto import selfcal_v1_pb2 as pb

from services.wire.mcap import Recording

__all__ = ["assess_recording", "robot_time", "write_report"]


def _series(rec: Recording):
    """(actions (K+1,) from 0, translation errors m, rotation errors rad (the guess's at 0),
    contacts per action (K,), verdicts (K,))."""
    T_true = rec.T_world_base_true
    ks = sorted(k for k in rec.estimates if k > 0)
    T = np.stack([codec.decode_pose(rec.info.T_world_base_guess)]
                 + [codec.decode_pose(rec.estimates[k].T_world_base) for k in ks])
    e_t = np.linalg.norm(T[:, :3] - T_true[:3], axis=1) if T_true is not None and len(ks) else None
    e_r = np.array([se3.geodesic_angle(t[3:], T_true[3:]) for t in T]) if e_t is not None else None
    contacts = [sum(e.contact for e in rec.events[k].events) if k in rec.events else 0 for k in ks]
    return np.array([0, *ks]), e_t, e_r, contacts, [rec.verdicts.get(k) for k in ks]


def robot_time(rec: Recording) -> dict[int, dict[str, float]]:
    """Robot time (s) by action and phase: from the driver's DONE statuses (each says its robot
    time by phase so far), else -- a recording made before they did -- from the robot/state
    batches, each sample one period of the stream's clock (its median step). {} where the driver
    keeps no robot time (the kinematic simulator). The driver's settling before the first action
    is no action's."""
    ends = sorted((m for m in (pb.ActionStatus.FromString(d) for name, _, d in rec.messages if name == "driver/status")
                   if m.state in (pb.ActionStatus.DONE, pb.ActionStatus.REFUSED) and m.robot_time_by_phase_s),
                  key=lambda m: m.action)
    if ends:
        out, before = {}, {}
        for m in ends:
            now = dict(m.robot_time_by_phase_s)
            out[m.action] = {p: t - before.get(p, 0.0) for p, t in now.items() if t > before.get(p, 0.0)}
            before = now
        return out
    batches = [pb.RobotStateBatch.FromString(d) for name, _, d in rec.messages if name == "robot/state"]
    steps = [np.median(b.stamp_ns[1:]) for b in batches if b.count > 1]  # stamps are delta-coded
    if not steps:
        return {}
    period = float(np.median(steps)) * STATE_QUANTA["stamp"]
    out: dict[int, dict[str, float]] = {}
    for b in batches:
        if b.action > 0:
            phases = out.setdefault(b.action, {})
            phases[b.phase] = phases.get(b.phase, 0.0) + b.count * period
    return out


def _robot_time_lines(rec: Recording) -> list[str]:
    """The arm's time, in all and by phase, and a table of it by action."""
    t = robot_time(rec)
    if not t:
        return []
    phases = [p for p in PHASES if any(p in row for row in t.values())]
    phases += sorted({p for row in t.values() for p in row} - set(phases))
    total = {p: sum(row.get(p, 0.0) for row in t.values()) for p in phases}
    whole = sum(total.values())
    lines = ["", f"Robot time: {whole:.0f} s over {len(t)} commands, the validation touches among them ("
             + ", ".join(f"{p} {total[p]:.0f} s, {100 * total[p] / whole:.0f}%" for p in phases) + ")", "",
             "| action | " + " | ".join(phases) + " | total (s) |", "|--:|" + "--:|" * (len(phases) + 1)]
    for k in sorted(t):
        lines.append(f"| {k} | " + " | ".join(f"{t[k].get(p, 0.0):.1f}" for p in phases)
                     + f" | {sum(t[k].values()):.1f} |")
    return lines


def assess_recording(rec: Recording):
    """The run's result quality (selfcal_core.calibrate.assess_run) from its recorded messages,
    as the launcher assessed it live; None before the first estimate."""
    from selfcal_core.calibrate import assess_run
    from selfcal_core.config import from_dict
    from selfcal_core.robot import RobotModel
    from selfcal_core.scene import load_scene
    from services.wire.follower import RunFollower

    cfg = from_dict(rec.config)
    robot = RobotModel.load(cfg.robot)
    follower = RunFollower(rec.T_world_base_true, robot)
    for k in sorted(rec.events):
        if k in rec.estimates and k in rec.verdicts:
            if k in rec.commands:
                follower.on("driver/command", rec.commands[k], 0.0)
            for topic, msgs in (("contact/events", rec.events), ("estimator/estimate", rec.estimates),
                                ("verifier/verdict", rec.verdicts)):
                follower.on(topic, msgs[k], 0.0)
    return assess_run(cfg, load_scene(rec.info.object).env, robot.cloud, follower.records,
                      rec.T_world_base_true, codec.decode_validation(rec.result) if rec.result is not None else None)


def _quality_figure(rec: Recording, quality, path: str, plt) -> None:
    """1-sigma per axis over the actions with the thresholds of C; the residuals' histogram."""
    conv = rec.config["convergence"]
    ks = sorted(k for k in rec.estimates if k > 0)
    std = np.sqrt(np.maximum(np.array([list(rec.estimates[k].variance) for k in ks]), 0.0)) if ks else np.zeros((0, 6))
    fig, (ax_t, ax_r, ax_h) = plt.subplots(3, 1, figsize=(7, 8))
    for i, (name, c) in enumerate(zip("xyz", ("tab:blue", "tab:orange", "tab:green"))):
        ax_t.plot(ks, 100 * std[:, i], "o-", ms=3, color=c, label=name)
        ax_r.plot(ks, np.degrees(std[:, 3 + i]), "o-", ms=3, color=c, label=("roll", "pitch", "yaw")[i])
    ax_t.axhline(100 * conv["theta_std_trans"], color="black", ls="--", lw=1, label="threshold")
    ax_r.axhline(np.degrees(conv["theta_std_rot"]), color="black", ls="--", lw=1, label="threshold")
    for ax, unit in ((ax_t, "1-sigma (cm)"), (ax_r, "1-sigma (deg)")):
        ax.set_yscale("log")
        ax.set_ylabel(unit)
        ax.set_xlabel("actions")
        ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    if quality is not None and quality.residuals.count:
        ax_h.hist(100 * quality.residuals.distance, bins=30, color="tab:purple")
        ax_h.axvline(0.0, color="black", lw=1)
    ax_h.set_xlabel("contact residual at the estimate (cm; > 0 a gap, < 0 in the surface)")
    ax_h.set_ylabel("contacts")
    fig.suptitle(f"run {rec.info.run_id}: how far to trust it")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _verdict_lines(rec: Recording, quality) -> list[str]:
    res = rec.result
    if quality is None:
        return ["**Verdict: no estimate** (the run ended before its first update)"]
    problems = ([] if res is not None and res.converged else
                [f"the run did not converge ({res.stop_reason if res is not None else 'no RunResult recorded'})"])
    problems += quality.warnings
    val = quality.validation or (codec.decode_validation(res) if res is not None else None)
    if val is not None and val.planned and not val.passed:
        problems.append(f"validation: {len(val.failed())} of {len(val.checks)} touches off by more than "
                        f"{100 * val.tolerance:.2f} cm or without contact")
    s, r = quality.std, quality.residuals
    lines = ["**Verdict: trusted**" if not problems else "**Verdict: not trusted**", ""]
    lines += [f"- {p}" for p in problems]
    lines += [f"- 1-sigma: x {100 * s[0]:.2f}, y {100 * s[1]:.2f}, z {100 * s[2]:.2f} cm; roll "
              f"{np.degrees(s[3]):.2f}, pitch {np.degrees(s[4]):.2f}, yaw {np.degrees(s[5]):.2f} deg",
              f"- residuals of {r.count} contacts on the mesh: RMS {100 * r.rms:.2f} cm, max {100 * r.max_abs:.2f} cm "
              f"(threshold RMS {100 * r.threshold:.2f} cm); worst actions "
              + ", ".join(f"{a} ({100 * d:.2f} cm)" for a, d in r.worst_actions())]
    if val is not None and val.checks:
        lines.append("- validation touches: " + ", ".join(
            f"{c.action} {'no contact' if c.error is None else f'{100 * c.error:+.2f} cm'}" for c in val.checks)
            + f" (tolerance {100 * val.tolerance:.2f} cm)")
    if val is not None and val.earlier:
        lines.append("- failed checks of earlier estimates, after which the run went on: " + ", ".join(
            f"{c.action} {'no contact' if c.error is None else f'{100 * c.error:+.2f} cm'}" for c in val.earlier))
    if quality.observability.excited:  # (else a warning above says which direction is weak)
        lines.append(f"- observability: every direction constrained, the weakest "
                     f"{quality.observability.ratios[0]:.0f}x more weakly than the best")
    return lines


def write_report(rec: Recording, out_dir: str) -> tuple[str, str]:
    """Writes errors.png, quality.png and report.md into out_dir; returns the paths of the
    first and the last."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    ks, e_t, e_r, contacts, verdicts = _series(rec)
    png, md = os.path.join(out_dir, "errors.png"), os.path.join(out_dir, "report.md")
    quality_png = os.path.join(out_dir, "quality.png")
    quality = assess_recording(rec)
    _quality_figure(rec, quality, quality_png, plt)
    fig, (ax_t, ax_r) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    if e_t is not None:
        ax_t.plot(ks, 100 * e_t, "o-", color="tab:blue", ms=3)
        ax_r.plot(ks, np.degrees(e_r), "o-", color="tab:red", ms=3)
        ok = np.array([False] + [v is not None and v.confident and v.stable and v.consistent for v in verdicts])
        ax_t.plot(ks[ok], 100 * e_t[ok], "s", mfc="none", color="black", ms=7, label="C, S and V hold")
        ax_t.plot(ks[:1], 100 * e_t[:1], "D", color="gray", ms=6, label="initial guess")
        ax_t.legend(loc="upper right", fontsize=8)
        for ax in (ax_t, ax_r):
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
    else:
        ax_t.text(0.5, 0.5, "no ground truth in this run (a real robot)", ha="center", transform=ax_t.transAxes)
    ax_t.set_ylabel("translation error (cm)")
    ax_r.set_ylabel("rotation error (deg)")
    ax_r.set_xlabel("actions")
    ax_r.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.suptitle(f"run {rec.info.run_id}: {rec.info.object}")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)

    res = rec.result
    actions = len(ks) - 1
    lines = [f"# Run {rec.info.run_id}", "", *_verdict_lines(rec, quality), "",
             f"- object: {rec.info.object}, seed {rec.info.seed}, revision {rec.info.git_revision or 'unknown'}",
             f"- actions: {actions}; stopped: {res.stop_reason if res is not None else 'no RunResult recorded'}",
             f"- contacts per action: {np.mean(contacts):.1f}" if actions else "- no actions"]
    if e_t is not None:
        lines += [f"- initial error (the guess, action 0): {100 * e_t[0]:.2f} cm, {np.degrees(e_r[0]):.2f} deg"]
    if e_t is not None and actions:
        final = f"{100 * e_t[-1]:.2f} cm, {np.degrees(e_r[-1]):.2f} deg"
        if quality is not None and quality.refinement is not None:  # the result is the refined pose
            t, r = pose_errors(quality.T_world_base, rec.T_world_base_true)
            final = f"{100 * t:.2f} cm, {np.degrees(r):.2f} deg (the filter's: {final})"
        lines += [f"- final error: {final}",
                  f"- first action under 1 cm and 1 deg: "
                  f"{next((int(k) for k, a, b in zip(ks[1:], e_t[1:], e_r[1:]) if a < 0.01 and b < np.radians(1)), 'none')}"]
    est = quality.T_world_base if quality is not None else None
    if est is not None:
        lines += [f"- estimate T_world_base: xyz {np.round(est[:3], 4).tolist()} m, rpy "
                  f"{np.round(np.degrees(se3.rpy_from_quat(est[3:])), 2).tolist()} deg"
                  + (" (refined)" if quality.refinement is not None else "")]
    lines += _robot_time_lines(rec)
    lines += ["", "![errors](errors.png)", "", "![quality](quality.png)", ""]
    with open(md, "w") as f:
        f.write("\n".join(lines))
    return png, md
