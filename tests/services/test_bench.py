"""`selfcal bench accuracy`, small: two objects x one seed with the kinematic simulator at a
reduced size; the table comes out with sane values, and a second call resumes (runs nothing).
Then `selfcal bench sweep` over its recordings."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

ARGS = ["bench", "accuracy", "--objects", "table,nightstand", "--seeds", "1", "--driver", "kinematic", "--set",
        "filter.particles=2000", "--set", "sdf.resolution=0.004", "--set", "max_actions=4", "--jobs", "2"]


def test_bench_accuracy_tabulates_every_run_and_resumes(tmp_path):
    p = subprocess.run([sys.executable, "-m", "services.cli", *ARGS, "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=1200)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "[2/2]" in p.stdout and "ETA" in p.stdout
    res = json.loads((tmp_path / "results.json").read_text())
    assert sorted((r["object"], r["seed"]) for r in res["runs"]) == [("nightstand", 1), ("table", 1)]
    for obj, s in res["summary"].items():
        assert s["runs"] == 1 and s["failed"] == 0 and 0.0 <= s["convergence_rate"] <= 1.0
        assert 0.0 < s["translation_cm"][0] < 15.0 and s["translation_cm"][1] >= 0.0
        assert 1 <= s["actions"][0] <= 4
    for r in res["runs"]:  # the per-run result.json and recording are kept
        assert (tmp_path / f"{r['object']}-s{r['seed']}" / "result.json").is_file()
        assert (tmp_path / f"{r['object']}-s{r['seed']}" / "run.mcap").stat().st_size > 10_000
    table = (tmp_path / "table.md").read_text()
    assert "| table (paper, Gazebo) | | | | 0.51 ± 0.17 |" in table
    mean = res["summary"]["table"]["translation_cm"]
    assert "| table | 1 | " in table and f"{mean[0]:.2f} ± {mean[1]:.2f}" in table
    every = [100 * r["translation_error_m"] for r in res["runs"]]
    assert res["all_objects"]["runs"] == 2 and res["all_objects"]["translation_cm"][0] == pytest.approx(sum(every) / 2)
    assert "| all objects | 2 | " in table
    # the kinematic simulator has no arm clock and no contact forces: those columns say so; its
    # touches are of the object (the truth's mesh), so none is a false contact
    assert "| robot time (s) | true peak (N) | false contacts |" in table
    assert res["summary"]["table"]["robot_time_s"] is None and res["summary"]["table"]["max_true_force_n"] is None
    assert table.splitlines()[4].endswith("| - | - | 0 |"), table
    assert all(r["false_contacts"] == 0 for r in res["runs"]) and res["all_objects"]["false_contacts"] == 0
    again = subprocess.run([sys.executable, "-m", "services.cli", *ARGS, "--out", str(tmp_path)], capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0 and "2 done before" in again.stdout and "[1/2]" not in again.stdout

    # the sweep: sigma_P at the recorded value (0.005) must give the recorded runs back exactly
    sweep_out = tmp_path / "sweep"
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "sweep", "--param", "sigma_p=0.005,0.02",
                        "--from", str(tmp_path), "--objects", "table,nightstand", "--seeds", "1", "--jobs", "2",
                        "--out", str(sweep_out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "[4/4]" in p.stdout and "ETA" in p.stdout
    sw = json.loads((sweep_out / "results.json").read_text())
    assert sw["key"] == "filter.sigma_p" and len(sw["runs"]) == 4
    # (a sweep measures the filter's estimate: the live runs' before their refinement)
    live = {(r["object"], r["seed"]): r["history"][-1] for r in res["runs"]}
    for r in sw["runs"]:
        assert r["config"]["filter"]["sigma_p"] == r["value"]
        if r["value"] == 0.005:
            assert r["identical_to_recording"]
            assert r["translation_error_m"] == live[(r["object"], r["seed"])]["translation_error_m"]
    changed = [r for r in sw["runs"] if r["value"] == 0.02]
    assert all(not r["identical_to_recording"] for r in changed)
    assert any(r["translation_error_m"] != live[(r["object"], r["seed"])]["translation_error_m"] for r in changed)
    for s in sw["summary"]:
        errs = [100 * r["translation_error_m"] for r in sw["runs"] if r["value"] == s["value"]]
        assert s["all"][0] == pytest.approx(sum(errs) / 2)
        assert s["update_time_s"][0] > 0
    md = (sweep_out / "sweep.md").read_text()
    assert "| 0.005 |" in md and "| 0.02 |" in md
    import matplotlib.image

    img = matplotlib.image.imread(sweep_out / "sigma_p.png")
    assert img.shape[0] > 300 and img[..., :3].std() > 0.05  # a drawn figure, not a blank page
    # a sweep pack (no robot model, no MCAP needed to run it) gives the very same re-estimates
    pack = tmp_path / "pack.npz"
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "sweep", "--pack", str(pack), "--from",
                        str(tmp_path), "--objects", "table,nightstand", "--seeds", "1"], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0 and pack.is_file(), p.stdout[-3000:] + p.stderr[-3000:]
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "sweep", "--param", "sigma_p=0.005,0.02",
                        "--from", str(pack), "--objects", "table,nightstand", "--seeds", "1", "--out",
                        str(tmp_path / "sweep-pack")], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    packed = json.loads((tmp_path / "sweep-pack" / "results.json").read_text())
    assert [r["translation_error_m"] for r in packed["runs"]] == [r["translation_error_m"] for r in sw["runs"]]
    assert [r["actions"] for r in packed["runs"]] == [r["actions"] for r in sw["runs"]]
