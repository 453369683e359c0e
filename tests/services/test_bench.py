"""`selfcal bench accuracy`, small: two objects x two seeds with the kinematic simulator at a
reduced size; the table comes out with sane values, and a second call resumes (runs nothing)."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

ARGS = ["bench", "accuracy", "--objects", "table,nightstand", "--seeds", "2", "--driver", "kinematic", "--set",
        "filter.particles=3000", "--set", "sdf.resolution=0.004", "--set", "max_actions=10", "--jobs", "2"]


def test_bench_accuracy_tabulates_every_run_and_resumes(tmp_path):
    p = subprocess.run([sys.executable, "-m", "services.cli", *ARGS, "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=1200)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "[4/4]" in p.stdout and "ETA" in p.stdout
    res = json.loads((tmp_path / "results.json").read_text())
    assert sorted((r["object"], r["seed"]) for r in res["runs"]) == [("nightstand", 1), ("nightstand", 2),
                                                                     ("table", 1), ("table", 2)]
    for obj, s in res["summary"].items():
        assert s["runs"] == 2 and s["failed"] == 0 and 0.0 <= s["convergence_rate"] <= 1.0
        assert 0.0 < s["translation_cm"][0] < 15.0 and s["translation_cm"][1] >= 0.0
        assert 1 <= s["actions"][0] <= 10
    for r in res["runs"]:  # the per-run result.json is kept
        assert (tmp_path / f"{r['object']}-s{r['seed']}" / "result.json").is_file()
    table = (tmp_path / "table.md").read_text()
    assert "| table (paper, Gazebo) | | | | 0.51 ± 0.17 |" in table
    mean = res["summary"]["table"]["translation_cm"]
    assert "| table | 2 | " in table and f"{mean[0]:.2f} ± {mean[1]:.2f}" in table
    again = subprocess.run([sys.executable, "-m", "services.cli", *ARGS, "--out", str(tmp_path)], capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0 and "4 done before" in again.stdout and "[1/4]" not in again.stdout
