"""The pipeline end to end: real service processes over real Zenoh sessions on loopback (free
ports, no multicast), a real MCAP file. (Two launches that only meet through a router:
tests/deploy/test_deploy.py, with the secured deployment.)"""

import json

import numpy as np
import pytest

from tests.launching import alive

pytestmark = pytest.mark.slow

def read_mcap(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        s = r.get_summary()
        counts = {c.topic.removeprefix("/selfcal/"): s.statistics.channel_message_counts.get(i, 0) for i, c in s.channels.items()}
        n = sum(1 for _ in r.iter_messages())  # every chunk decompresses and checks out
    return counts, n


def test_launch_runs_six_processes_records_everything_and_leaves_none(launched_run):
    out, log, launcher = launched_run
    result = json.loads((out / "result.json").read_text())
    pids = result["services"]
    # said once, between the start and the first action
    lines = log.splitlines()
    up = [i for i, ln in enumerate(lines) if ln.startswith("all services up after ")]
    first = next(i for i, ln in enumerate(lines) if ln.startswith("action "))
    assert len(up) == 1 and up[0] < first, lines
    assert lines[up[0] - 1].startswith(("started ", "waiting for ")), lines
    assert set(pids) == {"recorder", "driver", "contact", "estimator", "verifier", "planner"}
    assert len(set(pids.values())) == 6 and launcher not in pids.values()
    assert not [n for n, pid in pids.items() if alive(pid)]
    assert result["actions"] == len(result["history"]) == 4
    counts, n = read_mcap(out / "run.mcap")
    for topic, expected in [("driver/command", 4), ("contact/events", 4), ("estimator/estimate", 4),
                            ("verifier/verdict", 4), ("run/info", 1), ("run/result", 1), ("driver/events", 4),
                            ("estimator/tf", 4), ("estimator/particles", 4), ("planner/candidates", 4)]:
        assert counts.get(topic) == expected, (topic, counts)
    assert counts["driver/status"] == 8  # accepted + done per action
    assert n == sum(counts.values())
    assert sum(h["events"] for h in result["history"]) > 0
    # assessed from the messages: every contact of the run has its residual
    q = result["quality"]
    assert q["residuals"]["contacts"] == sum(h["contacts"] for h in result["history"]) > 0
    assert len(result["covariance"]) == 6 and np.allclose(np.sqrt(np.diag(result["covariance"])), result["std"])


def test_a_service_that_does_not_stop_logs_where_it_is_stuck_and_is_killed(tmp_path, monkeypatch, caplog):
    """launch stops a child with SIGTERM; one still there after STOP_GRACE is asked for its
    threads' stacks (every selfcal process dumps them on SIGUSR1) and then killed."""
    import logging
    import subprocess
    import sys
    import time

    from services.cli import launch

    child = ("import signal, sys, time\n"
             "import services.cli as cli\n"
             "def stuck_where_sigterm_cannot_end_it(args):\n"
             "    signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
             "    print('stuck', flush=True)\n"
             "    time.sleep(60)\n"
             "cli._VERBS['router'] = stuck_where_sigterm_cannot_end_it\n"
             "sys.exit(cli.main(['router']))\n")
    log_path = tmp_path / "verifier.log"
    with open(log_path, "w") as f:
        p = subprocess.Popen([sys.executable, "-c", child], stdout=f, stderr=subprocess.STDOUT)
    t_end = time.monotonic() + 60
    while "stuck" not in log_path.read_text() and time.monotonic() < t_end:
        time.sleep(0.1)
    monkeypatch.setattr(launch, "STOP_GRACE", 0.5)
    with caplog.at_level(logging.WARNING, logger="services.cli.launch"):
        launch._terminate({"verifier": p}, str(tmp_path))
    assert p.returncode == -9
    assert "in stuck_where_sigterm_cannot_end_it" in log_path.read_text()
    assert f"verifier (pid {p.pid}) did not stop within 0.5 s of SIGTERM" in caplog.text
    assert str(log_path) in caplog.text


def test_a_launcher_stuck_while_stopping_ends_with_its_stacks():
    """The launcher's stop and close are bounded one by one; `ended_within` bounds them together:
    a process whose main thread is stuck there, in C (a sleep that holds no lock the watchdog
    needs), ends with exit code 1 and every thread's stack on fd 2; one that gets through in time
    goes on as if it were not there."""
    import subprocess
    import sys
    import time

    code = ("import sys, time\n"
            "from services.cli.service import ended_within\n"
            "with ended_within(float(sys.argv[1])):\n"
            "    time.sleep(float(sys.argv[2]))\n"
            "time.sleep(float(sys.argv[3]))\n"
            "print('after', flush=True)\n")
    t0 = time.monotonic()
    stuck = subprocess.run([sys.executable, "-c", code, "1", "60", "0"], capture_output=True, text=True, timeout=50)
    assert stuck.returncode == 1 and time.monotonic() - t0 < 30
    assert "Timeout (0:00:01)!" in stuck.stderr and 'File "<string>", line 4 in <module>' in stuck.stderr, stuck.stderr
    fine = subprocess.run([sys.executable, "-c", code, "1", "0", "2"], capture_output=True, text=True, timeout=50)
    assert fine.returncode == 0 and fine.stdout == "after\n", (fine.returncode, fine.stderr)
