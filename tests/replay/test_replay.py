"""Replay of a recorded pipeline run (the launch of tests/conftest.py): bit for bit with the
recorded config, a different but valid run with overrides, refusals of bad input, and the
recorded messages republished onto Zenoh."""

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from replay import read_recording, replay
from services.wire import topics
from services.cli.launch import free_port

pytestmark = pytest.mark.slow


def selfcal(*args):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=600)


def test_replay_reproduces_the_recorded_estimates_and_verdicts(launched_run, tmp_path):
    out, _, _ = launched_run
    rec = read_recording(str(out / "run.mcap"))
    assert sorted(rec.events) == [1, 2, 3, 4] and rec.result.actions == 4
    r = replay(rec)
    assert r.difference is None
    # bit for bit: the replayed messages serialize to the recorded bytes (the update time aside)
    for est in r.estimates:
        recorded = rec.estimates[est.action]
        est.update_time_s = recorded.update_time_s
        assert est.SerializeToString() == recorded.SerializeToString()
    assert [v.SerializeToString() for v in r.verdicts] == [rec.verdicts[k].SerializeToString() for k in range(1, 5)]

    p = selfcal("replay", str(out / "run.mcap"), "--out", str(tmp_path / "same"))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "identical to the recording" in p.stdout
    live = json.loads((out / "result.json").read_text())
    again = json.loads((tmp_path / "same" / "result.json").read_text())
    assert again["identical_to_recording"] is True and again["actions"] == live["actions"] == 4
    assert again["estimate"] == live["estimate"] and again["translation_error_m"] == live["translation_error_m"]
    assert again["stop_reason"] == "max_actions"
    # the launcher assessed the run from the services' messages, the replay from the recording
    assert again["quality"]["residuals"]["distance_m"] == live["quality"]["residuals"]["distance_m"]
    assert again["covariance"] == live["covariance"] and again["quality"]["observability"]["information"] == \
        live["quality"]["observability"]["information"]


def test_replay_with_overrides_re_estimates_and_writes_a_valid_run(launched_run, tmp_path):
    out, _, _ = launched_run
    p = selfcal("replay", str(out / "run.mcap"), "--set", "filter.particles=2000", "--set", "actions.standoff=0.1",
                "--out", str(tmp_path / "m2000"))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "differs from the recording, first at action 1: Estimate" in p.stdout
    assert "actions.standoff shaped the actions" in p.stdout  # replay cannot change the actions taken
    result = json.loads((tmp_path / "m2000" / "result.json").read_text())
    live = json.loads((out / "result.json").read_text())
    assert result["config"]["filter"]["particles"] == 2000 and result["identical_to_recording"] is False
    assert result["actions"] == 4 and result["estimate"] != live["estimate"]
    assert np.isfinite(result["translation_error_m"]) and result["translation_error_m"] < 0.3
    # the replayed run is a recording of its own, and replays as itself
    again = selfcal("replay", str(tmp_path / "m2000" / "replay.mcap"), "--out", str(tmp_path / "again"))
    assert again.returncode == 0 and "identical to the recording" in again.stdout, again.stdout + again.stderr


def test_replay_refuses_what_is_not_a_recording(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_bytes(b"not an mcap file")
    p = selfcal("replay", str(bad))
    assert p.returncode == 2 and "notes.mcap: not a readable MCAP file" in p.stderr and "Traceback" not in p.stderr
    p = selfcal("replay", str(tmp_path / "missing.mcap"))
    assert p.returncode == 2 and "missing.mcap: no such file" in p.stderr


def test_republish_puts_the_recording_back_on_zenoh(launched_run):
    import zenoh

    out, _, _ = launched_run
    rec = read_recording(str(out / "run.mcap"))
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    got = []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.append(str(sample.key_expr))

    session.declare_subscriber("selfcal/again/**", on)
    try:
        time.sleep(0.5)
        p = selfcal("replay", str(out / "run.mcap"), "--republish", "--rate", "0", "--run-id", "again", "--connect",
                    f"tcp/127.0.0.1:{port}")
        assert p.returncode == 0, p.stdout + p.stderr
        time.sleep(1.0)
        with lock:
            estimates = [k for k in got if k == topics.key("again", "estimator/estimate")]
            commands = [k for k in got if k == topics.key("again", "driver/command")]
        assert len(estimates) == len(rec.estimates) and len(commands) == 4
        assert f"republished {len(rec.messages)} messages" in p.stdout
    finally:
        session.close()


def test_republish_rejects_a_negative_rate(launched_run):
    out, _, _ = launched_run
    from replay import republish

    with pytest.raises(ValueError, match="--rate -1"):
        republish(read_recording(str(out / "run.mcap")), argparse.Namespace(), rate=-1)
