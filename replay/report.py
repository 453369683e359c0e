"""`selfcal report RUN.mcap`: a figure like Fig. 6a of the paper -- the estimate's translation and
rotation error against the number of actions, with the actions the verifier judged confident,
stable and consistent marked -- and a short markdown summary, next to the run."""

from __future__ import annotations

import os

import numpy as np

from selfcal_core import se3
from services.wire import codec

from services.wire.mcap import Recording

__all__ = ["write_report"]


def _series(rec: Recording):
    """(actions (K,), translation errors m, rotation errors rad, contacts per action, verdicts)."""
    T_true = rec.T_world_base_true
    ks = sorted(k for k in rec.estimates if k > 0)
    T = np.stack([codec.decode_pose(rec.estimates[k].T_world_base) for k in ks]) if ks else np.zeros((0, 7))
    e_t = np.linalg.norm(T[:, :3] - T_true[:3], axis=1) if T_true is not None and len(ks) else None
    e_r = np.array([se3.geodesic_angle(t[3:], T_true[3:]) for t in T]) if e_t is not None else None
    contacts = [sum(e.contact for e in rec.events[k].events) if k in rec.events else 0 for k in ks]
    return np.array(ks), e_t, e_r, contacts, [rec.verdicts.get(k) for k in ks]


def write_report(rec: Recording, out_dir: str) -> tuple[str, str]:
    """Writes errors.png and report.md into out_dir; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    ks, e_t, e_r, contacts, verdicts = _series(rec)
    png, md = os.path.join(out_dir, "errors.png"), os.path.join(out_dir, "report.md")
    fig, (ax_t, ax_r) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    if e_t is not None:
        ax_t.plot(ks, 100 * e_t, "o-", color="tab:blue", ms=3)
        ax_r.plot(ks, np.degrees(e_r), "o-", color="tab:red", ms=3)
        ok = np.array([v is not None and v.confident and v.stable and v.consistent for v in verdicts], dtype=bool)
        ax_t.plot(ks[ok], 100 * e_t[ok], "s", mfc="none", color="black", ms=7, label="C, S and V hold")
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
    lines = [f"# Run {rec.info.run_id}", "",
             f"- object: {rec.info.object}, seed {rec.info.seed}, revision {rec.info.git_revision or 'unknown'}",
             f"- actions: {len(ks)}; stopped: {res.stop_reason if res is not None else 'no RunResult recorded'}",
             f"- contacts per action: {np.mean(contacts):.1f}" if len(ks) else "- no actions"]
    if e_t is not None and len(ks):
        lines += [f"- final error: {100 * e_t[-1]:.2f} cm, {e_r[-1]:.4f} rad ({np.degrees(e_r[-1]):.2f} deg)",
                  f"- first action under 1 cm and 0.02 rad: "
                  f"{next((int(k) for k, a, b in zip(ks, e_t, e_r) if a < 0.01 and b < 0.02), 'none')}"]
    est = codec.decode_pose(rec.estimates[ks[-1]].T_world_base) if len(ks) else None
    if est is not None:
        lines += [f"- estimate T_world_base: xyz {np.round(est[:3], 4).tolist()}, "
                  f"quat_xyzw {np.round(est[3:], 4).tolist()}"]
    lines += ["", "![errors](errors.png)", ""]
    with open(md, "w") as f:
        f.write("\n".join(lines))
    return png, md
