"""`selfcal report`: the errors-vs-actions figure and the summary of a recorded run."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.slow


def test_report_draws_the_errors_and_summarizes_the_run(launched_run, tmp_path):
    out, _, _ = launched_run
    p = subprocess.run([sys.executable, "-m", "services.cli", "report", str(out / "run.mcap"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    with Image.open(tmp_path / "errors.png") as im:
        assert im.format == "PNG" and im.size[0] > 600 and im.size[1] > 500
        # not a blank canvas: the two error curves are drawn in their colours
        colours = {c for _, c in im.convert("RGB").getcolors(1 << 20)}
    assert any(r < 60 and 90 < g < 140 and b > 160 for r, g, b in colours)  # tab:blue, translation
    assert any(r > 190 and g < 60 and b < 60 for r, g, b in colours)  # tab:red, rotation
    result = json.loads((out / "result.json").read_text())
    md = (tmp_path / "report.md").read_text()
    assert f"actions: {result['actions']}" in md and "stopped: max_actions" in md
    assert f"final error: {result['translation_error_m'] * 100:.2f} cm, {np.degrees(result['rotation_error_rad']):.2f} deg" \
        in md
    assert "![errors](errors.png)" in md and "![quality](quality.png)" in md
    # the verdict on top: 4 actions without converging is not a result to use; the report's
    # assessment from the recording is the launcher's from the live messages
    assert md.splitlines()[2] == "**Verdict: not trusted**" and "- the run did not converge (max_actions)" in md
    q = result["quality"]
    assert f"residuals of {q['residuals']['contacts']} contacts on the mesh: RMS {100 * q['residuals']['rms_m']:.2f} cm" in md
    with Image.open(tmp_path / "quality.png") as im:
        assert im.size[1] > 800 and len(im.convert("RGB").getcolors(1 << 20)) > 50  # drawn, not blank
