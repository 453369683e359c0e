"""`selfcal verify`: a stored calibration checked by touching, with the kinematic simulator. The
right pose passes; the robot 1 cm higher than the calibration says fails, by about that much."""

import json
import subprocess
import sys

import numpy as np
import pytest

from selfcal_core import se3
from selfcal_core.objects import BUILTIN_OBJECTS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A result.json whose estimate is the table's true placement."""
    T = BUILTIN_OBJECTS["table"].default_T_world_base
    path = tmp_path_factory.mktemp("cal") / "result.json"
    path.write_text(json.dumps({"estimate": {"xyz": T[:3].tolist(), "quat_xyzw": T[3:].tolist()},
                                "covariance": (np.eye(6) * 1e-6).tolist(), "converged": True}))
    return path, T


def verify(stored_path, out, *extra):
    return subprocess.run([sys.executable, "-m", "services.cli", "verify", "--calibration", str(stored_path),
                           "--object", "table", "--set", "sdf.resolution=0.004", "--particles", "1000",
                           "--out", str(out), *extra], capture_output=True, text=True, timeout=600)


def test_the_right_calibration_passes(stored, tmp_path):
    path, _ = stored
    p = verify(path, tmp_path / "v")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    report = json.loads((tmp_path / "v" / "verify.json").read_text())
    assert report["passed"] and len(report["checks"]) == 3
    assert all(c["error_m"] is not None and abs(c["error_m"]) < 0.002 for c in report["checks"])
    r = np.array([c["r_world"] for c in report["checks"]])
    assert np.min(np.linalg.norm(r[:, None] - r[None], axis=2)[np.triu_indices(3, 1)]) >= 0.05  # spread out
    assert "PASS: 3 touches" in p.stdout


def test_a_robot_that_moved_fails(stored, tmp_path):
    path, T = stored
    moved = se3.xyz_rpy_from_pose(se3.compose(se3.pose([0.0, 0.0, 0.01], [0, 0, 0, 1]), T))
    p = verify(path, tmp_path / "v", "--true-pose", *map(str, moved), "--touches", "4")
    assert p.returncode == 1, p.stdout[-3000:] + p.stderr[-3000:]
    report = json.loads((tmp_path / "v" / "verify.json").read_text())
    assert not report["passed"] and len(report["checks"]) == 4
    assert report["max_abs_error_m"] == pytest.approx(0.01, abs=0.003)
    assert "FAIL:" in p.stdout and "re-calibrate (--prior" in p.stdout
