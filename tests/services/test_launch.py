"""The pipeline end to end: real service processes over real Zenoh sessions on loopback (free
ports, no multicast), a real MCAP file; one launch, and two launches that only meet through a
router."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from services.launch import free_port

pytestmark = pytest.mark.slow

RUN = ["--object", "table", "--seed", "2", "--particles", "3000", "--set", "sdf.resolution=0.004"]


def selfcal(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purposes
        return f.read().split(")")[-1].split()[0] != "Z"


def read_mcap(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        s = r.get_summary()
        counts = {c.topic.split("/", 2)[2]: s.statistics.channel_message_counts.get(i, 0) for i, c in s.channels.items()}
        n = sum(1 for _ in r.iter_messages())  # every chunk decompresses and checks out
    return counts, n


def test_launch_runs_six_processes_records_everything_and_leaves_none(tmp_path):
    out = tmp_path / "run"
    p = selfcal("launch", *RUN, "--max-actions", "4", "--out", str(out))
    log, _ = p.communicate(timeout=600)
    assert p.returncode == 0, log
    result = json.loads((out / "result.json").read_text())
    pids = result["services"]
    assert set(pids) == {"recorder", "driver", "contact", "estimator", "verifier", "planner"}
    assert len(set(pids.values())) == 6 and p.pid not in pids.values()
    assert not [n for n, pid in pids.items() if alive(pid)]
    assert result["actions"] == len(result["history"]) == 4
    counts, n = read_mcap(out / "run.mcap")
    for topic, expected in [("driver/command", 4), ("contact/events", 4), ("estimator/estimate", 4),
                            ("verifier/verdict", 4), ("run/info", 1), ("run/result", 1), ("driver/events", 4),
                            ("estimator/tf", 4), ("estimator/particles", 4)]:
        assert counts.get(topic) == expected, (topic, counts)
    assert counts["driver/status"] == 8  # accepted + done per action
    assert n == sum(counts.values())
    assert sum(h["events"] for h in result["history"]) > 0


def test_two_machines_meet_only_through_a_router(tmp_path):
    port = free_port()
    router = selfcal("router", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        time.sleep(1.0)
        common = [*RUN, "--max-actions", "2", "--run-id", "two", "--connect", f"tcp/127.0.0.1:{port}"]
        robot = selfcal("launch", *common, "--role", "driver,contact,recorder", "--out", str(tmp_path / "robot"))
        gpu = selfcal("launch", *common, "--role", "estimator,verifier,planner", "--out", str(tmp_path / "gpu"))
        log_gpu, _ = gpu.communicate(timeout=600)
        log_robot, _ = robot.communicate(timeout=120)
        assert gpu.returncode == 0, log_gpu
        assert robot.returncode == 0, log_robot
        result = json.loads((tmp_path / "gpu" / "result.json").read_text())
        assert result["actions"] == 2
        counts, _ = read_mcap(tmp_path / "robot" / "run.mcap")  # recorded on the robot host
        assert counts["estimator/estimate"] == 2 and counts["driver/command"] == 2
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=20)
