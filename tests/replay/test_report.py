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


def test_the_robot_time_is_counted_by_action_and_phase_from_the_recorded_stream():
    """Each recorded sample is one period of the stream's clock (here 1 ms): the settling before
    the first action is no action's, and a stream that skips a sample does not stretch the time."""
    from replay.report import _robot_time_lines, robot_time
    from selfcal_core.types import RobotState
    from services.wire import codec
    from services.wire.mcap import Recording
    from services.wire.proto import selfcal_v1_pb2 as pb

    t = [0.0]

    def batch(action, phase, n, step=1e-3):
        samples = []
        for _ in range(n):
            t[0] += step
            samples.append(RobotState(t[0], np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6)))
        return ("robot/state", 0, codec.encode_states(samples, 0, action, phase).SerializeToString())

    msgs = [batch(0, "tare", 300), batch(1, "transit", 2500), batch(1, "approach", 1200), batch(1, "transit", 500),
            batch(2, "transit", 100, step=2e-3), batch(2, "slide", 800), ("estimator/estimate", 0, b"")]
    rec = Recording("run.mcap", pb.RunInfo(), {}, {}, {}, {}, None, msgs)
    got = robot_time(rec)
    assert got.keys() == {1, 2}
    assert abs(got[1]["transit"] - 3.0) < 1e-9 and abs(got[1]["approach"] - 1.2) < 1e-9
    assert abs(got[2]["transit"] - 0.1) < 1e-9 and abs(got[2]["slide"] - 0.8) < 1e-9
    lines = _robot_time_lines(rec)
    assert lines[1] == ("Robot time: 5 s over 2 commands, the validation touches among them (transit 3 s, 61%, "
                        "approach 1 s, 24%, slide 1 s, 16%)")
    assert lines[3:] == ["| action | transit | approach | slide | total (s) |", "|--:|--:|--:|--:|--:|",
                         "| 1 | 3.0 | 1.2 | 0.0 | 4.2 |", "| 2 | 0.1 | 0.0 | 0.8 | 0.9 |"]
    assert _robot_time_lines(Recording("run.mcap", pb.RunInfo(), {}, {}, {}, {}, None, msgs[-1:])) == []
    # the driver's DONE statuses, where recorded, say it themselves: their robot time by phase so far
    def done(action, **so_far):
        return ("driver/status", 0, pb.ActionStatus(action=action, state=pb.ActionStatus.DONE,
                                                    robot_time_by_phase_s=so_far).SerializeToString())

    accepted = ("driver/status", 0, pb.ActionStatus(action=1, state=pb.ActionStatus.ACCEPTED).SerializeToString())
    statuses = [accepted, done(2, transit=7.0, slide=2.0, tare=0.5), done(1, transit=4.0, tare=0.5)]
    got = robot_time(Recording("run.mcap", pb.RunInfo(), {}, {}, {}, {}, None, msgs + statuses))
    assert got == {1: {"transit": 4.0, "tare": 0.5}, 2: {"transit": 3.0, "slide": 2.0}}
