"""Helpers for tests that run `selfcal launch` as a process: a launcher that has not ended in
time fails its test with where every process of the run was (their threads' stacks: every
selfcal process dumps them on SIGUSR1), the launcher's output and the end of each service log,
instead of a bare timeout."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

__all__ = ["alive", "children", "finish"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purposes
        return f.read().split(")")[-1].split()[0] != "Z"


def children(pid: int) -> list[int]:
    """The pids of a process's children (its services, for a launcher)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except FileNotFoundError:
        return []


def finish(p: subprocess.Popen, out: Path, timeout: float) -> str:
    """The launcher's whole output (p: stdout piped, text) once it has ended within timeout (s);
    else a test failure with the stacks of the launcher and its children, and their logs in
    out/logs."""
    try:
        return p.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        for pid in [p.pid, *children(p.pid)]:
            if alive(pid):
                os.kill(pid, signal.SIGUSR1)
        time.sleep(2.0)
        p.kill()
        told = [p.communicate()[0]]
        for log in sorted((Path(out) / "logs").glob("*.log")):
            told.append(f"\n== {log.name}\n" + "".join(log.read_text().splitlines(True)[-60:]))
        pytest.fail(f"the launcher had not ended after {timeout:g} s:\n" + "".join(told))
