"""Faults of a real pipeline (six processes on loopback): kill -9 of a service mid-run and
SIGTERM of the launcher each end the run within 30 s, with a result.json that names the cause,
a recording that replay reads, and no process left behind; a service stalled past its lease does
not end it."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from services.wire.mcap import read_recording

from tests.launching import alive, finish

pytestmark = pytest.mark.slow

RUN = ["launch", "--object", "table", "--seed", "2", "--particles", "3000", "--set", "sdf.resolution=0.004",
       "--max-actions", "8"]


def start(out, *extra):
    return subprocess.Popen([sys.executable, "-m", "services.cli", *RUN, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def read_until(p, pattern, timeout=300):
    """The launcher's lines up to the first that matches; its pids by service name."""
    lines, t_end = [], time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        assert line, "".join(lines)
        lines.append(line)
        if re.search(pattern, line):
            break
    started = next(ln for ln in lines if ln.startswith("started"))
    return lines, {n: int(pid) for n, pid in re.findall(r"(\w+) \(pid (\d+)\)", started)}


def ended(p, t_fault, lines, out):
    """The launcher's output once it has ended, within 30 s of the fault."""
    lines.append(finish(p, out, 60))
    assert time.monotonic() - t_fault < 30, "".join(lines)
    return "".join(lines)


def test_kill_9_of_the_estimator_ends_the_run_with_its_cause(tmp_path):
    p = start(tmp_path / "run")
    lines, pids = read_until(p, r"^action\s+2 ")
    os.kill(pids["estimator"], signal.SIGKILL)
    t_fault = time.monotonic()
    log = ended(p, t_fault, lines, tmp_path / "run")
    assert p.returncode == 1, log
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert re.fullmatch(r"service estimator died (during|after) action [2-9]", result["stop_reason"]), result["stop_reason"]
    assert result["converged"] is False and result["actions"] >= 2
    assert not [n for n, pid in pids.items() if alive(pid)]
    rec = read_recording(str(tmp_path / "run" / "run.mcap"))
    assert len(rec.events) >= 2 and rec.result is not None and rec.result.stop_reason == result["stop_reason"]


def test_sigterm_of_the_launcher_writes_the_result_and_stops_every_service(tmp_path):
    p = start(tmp_path / "run")
    lines, pids = read_until(p, r"^action\s+1 ")
    p.send_signal(signal.SIGTERM)
    t_fault = time.monotonic()
    log = ended(p, t_fault, lines, tmp_path / "run")
    assert p.returncode == 130, log
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["stop_reason"] == "interrupted" and result["actions"] >= 1 and result["converged"] is False
    assert result["estimate"]["xyz"] != result["initial_guess"]["xyz"]  # the last estimate, not the guess
    assert not [n for n, pid in pids.items() if alive(pid)]
    assert len(read_recording(str(tmp_path / "run" / "run.mcap")).events) >= 1


def test_a_service_stalled_past_its_lease_does_not_end_the_run(tmp_path):
    """The verifier stopped (SIGSTOP) for three of its 2 s leases: the router closes its link and
    its liveliness token goes; it comes back within the planner's LINK_GRACE, and so do the
    messages of the gap (the publishers' caches), and the run goes on to its end."""
    config = tmp_path / "lease.json5"
    config.write_text('{ transport: { link: { tx: { lease: 2000, keep_alive: 4 } } } }')
    p = start(tmp_path / "run", "--zenoh-config", str(config))
    lines, pids = read_until(p, r"^action\s+1 ")
    os.kill(pids["verifier"], signal.SIGSTOP)
    time.sleep(6.0)
    os.kill(pids["verifier"], signal.SIGCONT)
    lines.append(finish(p, tmp_path / "run", 240))
    log = "".join(lines)
    planner = (tmp_path / "run" / "logs" / "planner.log").read_text()
    assert "verifier's liveliness token is gone" in planner and "verifier is back after" in planner, planner
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["stop_reason"] in ("converged", "max_actions"), log
    assert result["actions"] >= 2 and p.returncode in (0, 3), log
    assert not [n for n, pid in pids.items() if alive(pid)]
