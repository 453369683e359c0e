"""`selfcal export` on a result.json: the robot's root link found from its config, the caveats
said on stderr and kept in the file, a missing file refused."""

import json
import subprocess
import sys


def test_cli_export_warns_about_an_unconverged_run_and_finds_the_root_link(tmp_path):
    result = {"estimate": {"xyz": [-0.7, -0.3, 0.75], "quat_xyzw": [0.0, 0.0, 0.0998, 0.995]}, "converged": False,
              "stop_reason": "max_actions", "config": {"robot": {"urdf": "fr3"}},
              "quality": {"warnings": ["insufficient excitation: yaw about z is not constrained at all"]}}
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result))
    p = subprocess.run([sys.executable, "-m", "services.cli", "export", str(path), "--format", "urdf"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert '<child link="base"/>' in p.stdout  # the FR3 URDF's root link
    assert "did not converge (stop reason: max_actions)" in p.stderr and "yaw about z" in p.stderr
    assert "CAUTION: the run did not converge" in p.stdout  # the file says so too
    p = subprocess.run([sys.executable, "-m", "services.cli", "export", str(tmp_path / "missing.json")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "missing.json: not a readable result.json" in p.stderr
