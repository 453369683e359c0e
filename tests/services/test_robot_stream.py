"""The raw robot stream over Zenoh: `selfcal launch --driver mujoco` (six processes, the 1 kHz
robot/state in batches from the driver to the contact service and the recorder) while a busy
loop takes one of the machine's cores from them. Nothing may be lost on the way, and the recording
must hold the stream the observation was made from, bit for bit, in ~25 B a sample."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.launching import finish

pytestmark = pytest.mark.slow

HOG = "import time\nt = time.monotonic() + 600\nwhile time.monotonic() < t: pass\n"  # bounded: 10 min at most


def test_no_robot_sample_is_lost_under_load_and_the_recording_holds_them_all(tmp_path):
    from replay.report import robot_time
    from selfcal_core.config import from_dict
    from selfcal_core.contact import ContactStream
    from selfcal_core.robot import RobotModel
    from selfcal_core.types import Outcome
    from services.driver import BATCH
    from services.wire import codec
    from services.wire.mcap import read_recording
    from services.wire.proto import selfcal_v1_pb2 as pb

    out = tmp_path / "run"
    hogs = [subprocess.Popen([sys.executable, "-c", HOG])]
    try:
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "launch", "--object", "table", "--seed", "1",
                              "--driver", "mujoco", "--particles", "1000", "--set", "sdf.resolution=0.004",
                              "--max-actions", "1", "--initial-error", "0.01", "0.01", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=os.environ | {"PYTHONPATH": os.getcwd()})
        said = finish(p, out, 300)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert p.returncode == 3, said[-6000:]  # its one action, not converged
    result = json.loads((out / "result.json").read_text())
    assert result["lost_samples"] == 0
    assert "never reached" not in said

    rec = read_recording(str(out / "run.mcap"))
    assert 1 in rec.commands and 1 in rec.events and 1 in rec.estimates, \
        f"the recorder missed messages of action 1; it recorded {sorted({t for t, _, _ in rec.messages})}"
    batches = [pb.RobotStateBatch.FromString(d) for t, _, d in rec.messages if t == "robot/state"]
    done = [pb.ActionStatus.FromString(d) for t, _, d in rec.messages if t == "driver/status"]
    done = [m for m in done if m.state == pb.ActionStatus.DONE]
    assert [m.action for m in done] == [1]
    # every sample numbered, none missing, none twice; as many of the action as its driver counted
    assert [b.seq for b in batches] == list(np.cumsum([0] + [b.count for b in batches[:-1]]))
    assert sum(b.count for b in batches if b.action == 1) == done[0].samples > 10_000
    assert max(b.count for b in batches) == BATCH
    assert os.path.getsize(out / "run.mcap") / sum(b.count for b in batches) < 30  # B a sample, all topics

    # the robot time by phase in result.json (from the driver's DONE) is the action's samples' by
    # phase (the arm's settling when the driver starts is no action's)
    cfg = from_dict(rec.config)
    phases = {}
    for b in batches:
        if b.action == 1:
            phases[b.phase] = phases.get(b.phase, 0) + b.count
    by_phase = result["robot_time_by_phase_s"]
    assert {p for p, t in by_phase.items() if t > 0} == set(phases) >= {"transit", "approach", "retract"}, by_phase
    for phase, n in phases.items():
        assert abs(by_phase[phase] - n * cfg.mujoco.timestep) < 1e-6, (phase, by_phase, phases)
    assert abs(sum(by_phase.values()) - result["sim_time_s"]) < 1e-6
    assert robot_time(rec).keys() == {1}  # what `selfcal report` reads from the recording alone
    for phase, seconds in robot_time(rec)[1].items():
        assert abs(seconds - by_phase[phase]) < 1e-6, (phase, seconds, by_phase)

    # the contact detector re-run over the recorded stream makes the recorded observation
    robot = RobotModel.load(cfg.robot)
    stream, events = ContactStream(robot, cfg.contact), None
    for b in batches:
        if b.action == 1:
            for s in codec.decode_states(b, robot.nq):
                assert stream.state(1, b.phase, rec.commands[1].event_spacing, s) is None
    events = stream.done(1, Outcome.parse(done[0].reason), done[0].samples)
    recorded = codec.decode_events(rec.events[1], robot.nq)
    assert events is not None and events.count == recorded.count > 0
    assert np.array_equal(events.q, recorded.q) and np.array_equal(events.contact, recorded.contact)
