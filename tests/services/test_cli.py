"""`selfcal calibrate` as a user runs it: a real subprocess, its exit status, output and files. (Bad
input: tests/services/test_bad_input.py.)"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh


def selfcal(*args, cwd=None, timeout=1200):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=os.environ | {"PYTHONPATH": os.getcwd()})


@pytest.mark.slow
def test_calibrate_table_end_to_end_converges_within_bounds(tmp_path):
    """The issue's acceptance run, with default parameters (L = 600, 2 mm SDF) but a fifth of
    the particles: the README's run at the default M = 100k takes 3.6 min on two cores, too long
    for the suite; the same loop, kernels and checks run here."""
    shown = selfcal("config", "show").stdout  # what the README's run uses
    assert "filter.particles = 100000" in shown and "sdf.resolution = 0.002" in shown
    out = selfcal("calibrate", "--object", "table", "--seed", "1", "--particles", "20000", "--out",
                  str(tmp_path / "run"))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["converged"] is True
    assert result["translation_error_m"] < 0.01
    assert result["rotation_error_rad"] < 0.02
    assert result["config"]["filter"]["particles"] == 20_000
    assert result["config"]["sdf"]["resolution"] == 0.002
    assert result["actions"] == len(result["history"]) and result["actions"] <= 60
    assert result["contacts_per_action"] > 1.0
    # the error it reports is the one of the estimate it reports
    est, truth = result["estimate"], result["truth"]
    assert np.isclose(np.linalg.norm(np.subtract(est["xyz"], truth["xyz"])), result["translation_error_m"])
    assert "converged after" in out.stdout and "action   1" in out.stdout
    # converged: the reported 1-sigma (the contacts' information at the refined pose) is under the
    # thresholds, the touches are explained, every direction seen
    cov = np.array(result["covariance"])
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > -1e-12)
    assert np.allclose(np.sqrt(np.diag(cov)), result["std"])
    assert max(result["std"][:3]) < 0.005 and max(result["std"][3:]) < 0.01
    q = result["quality"]
    assert q["trusted"] and q["residuals"]["rms_m"] < 0.002 and not q["observability"]["insufficient_excitation"]
    # exact touches: at the true pose the model explains every contact
    assert q["truth_residuals"]["contacts"] == q["residuals"]["contacts"] and q["truth_residuals"]["rms_m"] < 0.001
    assert "1-sigma x" in out.stdout and "residuals of" in out.stdout
    # then three validation touches, not counted among the actions, each within the tolerance
    v = result["validation"]
    assert v["passed"] and len(v["checks"]) == 3 and v["max_abs_error_m"] < 0.004
    assert [c["action"] for c in v["checks"]] == [result["actions"] + k for k in (1, 2, 3)]
    assert "validation: 3 of 3 touches" in out.stdout and ": PASS" in out.stdout


@pytest.mark.slow
def test_the_ur5_touches_the_table_under_mujoco_where_its_model_says(tmp_path):
    """Another arm in the physics: the UR5 (torque motors sized from its URDF's effort limits),
    two actions from 3 cm off. Every contact it reports lies on the table at the true pose (its
    kinematics and the simulation agree), the true force stays under the limit, and a run that
    has seen too little is not refined (the filter's estimate is the result)."""
    out = selfcal("calibrate", "--robot", "ur5", "--driver", "mujoco", "--object", "table", "--seed", "1",
                  "--particles", "3000", "--initial-error", "0.03", "0.03", "--max-actions", "2", "--set",
                  "sdf.resolution=0.004", "--out", str(tmp_path / "run"))
    assert out.returncode == 3, out.stdout[-3000:] + out.stderr[-3000:]  # out of actions, as asked
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["config"]["robot"]["ee_frame"] == "wrist_3_link" and len(result["config"]["robot"]["q_home"]) == 6
    assert [h["status"] for h in result["history"]] == ["touched", "touched"]
    assert all(h["contacts"] >= 5 for h in result["history"]) and result["false_contacts"] == 0
    truth = result["quality"]["truth_residuals"]
    assert truth["contacts"] == sum(h["contacts"] for h in result["history"]) and truth["rms_m"] < 0.002
    assert result["max_true_contact_force_n"] < result["config"]["contact"]["force_limit"]
    assert not result["quality"]["refined"] and "refinement" not in result
    assert "insufficient excitation" in out.stdout


@pytest.mark.slow
def test_calibrate_table_under_mujoco_closes_in_under_the_force_limit(tmp_path):
    """The MuJoCo driver through the whole loop: physics, noisy sensors, the contact detector; 5
    actions of the ~20 it takes to converge from 5 cm (benchmarks/ACCURACY.md has converged runs):
    early actions, under a wide posterior, transit slowly and take ~50 simulated seconds."""
    out = selfcal("calibrate", "--object", "table", "--driver", "mujoco", "--seed", "1", "--initial-error", "0.05",
                  "0.05", "--set", "filter.particles=30000", "--max-actions", "5", "--out", str(tmp_path / "run"))
    assert out.returncode == 3, out.stdout[-3000:] + out.stderr[-3000:]  # ran its actions, not converged
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["actions"] == 5 and result["stop_reason"] == "max_actions"
    assert all(h["status"] == "touched" for h in result["history"])
    initial = np.linalg.norm(np.subtract(result["initial_guess"]["xyz"], result["truth"]["xyz"]))
    assert result["translation_error_m"] < min(0.04, 0.5 * initial)
    limit = result["config"]["contact"]["force_limit"]
    assert 0.0 < result["max_contact_force_n"] < limit
    assert 0.0 < result["max_true_contact_force_n"] < limit  # the simulation's truth, not only what was measured
    assert result["sim_time_s"] > result["actions"] * 5.0  # simulated seconds, not a placeholder
    assert result["false_contacts"] == 0  # every contact event was a touch of the table
    assert f"{result['max_true_contact_force_n']:.1f} N true (the simulator's)" in out.stdout
    # the recording holds the driver's DONE statuses as a launched run's does: the report's robot
    # time by action adds up to result.json's
    from replay import read_recording
    from replay.report import robot_time

    by_action = robot_time(read_recording(str(tmp_path / "run" / "run.mcap")))
    assert sorted(by_action) == [1, 2, 3, 4, 5]
    for phase, seconds in result["robot_time_by_phase_s"].items():
        assert abs(sum(row.get(phase, 0.0) for row in by_action.values()) - seconds) < 1e-6, phase


@pytest.mark.slow
def test_calibrate_user_mesh_with_true_pose(tmp_path):
    """A user's mesh file: an L-shaped desk (two boxes) exported as STL, robot placed by --true-pose."""
    top = trimesh.creation.box(extents=(1.0, 0.6, 0.05), transform=trimesh.transformations.translation_matrix((0, 0, 0.725)))
    side = trimesh.creation.box(extents=(0.05, 0.6, 0.7), transform=trimesh.transformations.translation_matrix((0.475, 0, 0.35)))
    desk = trimesh.boolean.union([top, side], engine="manifold")
    path = tmp_path / "desk.stl"
    desk.export(path)
    # 20k particles and a 4 mm SDF: the suite's time
    out = selfcal("calibrate", "--object", str(path), "--true-pose", "-0.65", "0.05", "0.75", "0", "0", "0.1",
                  "--seed", "2", "--set", "filter.particles=20000", "--set", "sdf.resolution=0.004", "--out",
                  str(tmp_path / "run"))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["converged"] is True
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02


def test_config_show_gives_the_top_level_keys_their_own_reasons():
    """The top-level keys follow the last section's class in config.py: they are not its keys."""
    from services.cli.config import field_notes

    notes = field_notes()
    assert "exit 3" in notes["max_actions"]
    assert notes["prior_inflation"].startswith("how a stored covariance is inflated")
    assert not any(k.endswith(".prior_inflation") or k.endswith(".max_actions") for k in notes)
    assert "MuJoCo" in notes["refine.enabled"]
