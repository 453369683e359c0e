"""Helpers for tests that run `selfcal launch` as a process: a launcher that has not ended in
time fails its test with where every process of the run was (their threads' stacks: every
selfcal process dumps them on SIGUSR1), the launcher's output and the end of each service log,
instead of a bare timeout."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

__all__ = ["alive", "children", "finish", "main_thread_backtrace", "native_stacks", "threads"]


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


def threads(pid: int) -> list[str]:
    """One line per thread of a process: its id, name, state (R running, S sleeping, Z a zombie),
    the CPU seconds it has used in user space and in the kernel, and the kernel function it waits
    in: which thread spins (in its own code or in system calls), which one waits."""
    tick = os.sysconf("SC_CLK_TCK")
    lines = []
    for task in sorted(Path(f"/proc/{pid}/task").glob("*"), key=lambda t: int(t.name)):
        try:
            stat = (task / "stat").read_text()
            wchan = (task / "wchan").read_text() or "-"
        except OSError:  # it ended meanwhile
            continue
        name, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 2:].split()
        user, kernel = int(rest[11]) / tick, int(rest[12]) / tick  # utime, stime
        lines.append(f"  {task.name:>7} {name:<16} {rest[0]} {user:8.2f} s user {kernel:8.2f} s sys  {wchan}")
    return lines


def native_stacks(pid: int) -> str:
    """py-spy's dump of a process's Python threads with their native frames (zenoh's Rust ones
    among them), the busy ones (holding the GIL, running) first; what went wrong if it could not."""
    spy = Path(sys.executable).with_name("py-spy")
    try:
        done = subprocess.run([str(spy), "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                              timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"(no py-spy dump: {e})\n" + main_thread_backtrace(pid)
    if done.returncode != 0:
        return done.stdout + done.stderr[-1500:] + main_thread_backtrace(pid)
    head, *dumps = done.stdout.split("\nThread ")
    dumps = sorted(dumps, key=lambda d: "(idle)" in d.splitlines()[0])
    lines = "\n".join([head, *("Thread " + d for d in dumps)]).splitlines(True)
    return "".join(line[:200] + ("\n" if len(line) > 200 else "") for line in lines) + "\n" + done.stderr


def main_thread_backtrace(pid: int) -> str:
    """gdb's native backtrace of a process's main thread (where py-spy could not suspend it)."""
    try:
        done = subprocess.run(["gdb", "-p", str(pid), "-batch", "-ex", "thread 1", "-ex", "bt 40"],
                              capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"(no gdb backtrace: {e})\n"
    return "gdb, the main thread:\n" + "".join(line[:200] + "\n" for line in done.stdout.splitlines()
                                              if line.startswith("#"))


def finish(p: subprocess.Popen, out: Path, timeout: float) -> str:
    """The launcher's whole output (p: stdout piped, text) once it has ended within timeout (s);
    else a test failure that says where every process of the run was: first their threads (state,
    CPU time), then the launcher's native stacks (py-spy), its output with its threads' Python
    stacks at the end, then the end of each service log in out/logs (with the stacks of those
    still there)."""
    t0 = time.monotonic()
    try:
        return p.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        pids = [p.pid, *children(p.pid)]
        # more than timeout: this test's own process was held up too (a starved machine)
        told = [f"(waited {time.monotonic() - t0:.0f} s by this test's clock)\n",
                "threads (id, name, state, CPU, waiting in):\n"]
        for pid in pids:
            told.append(f" pid {pid}{' (the launcher)' if pid == p.pid else ''}:\n" + "".join(
                line + "\n" for line in threads(pid)))
        told.append("\n== the launcher's native stacks\n" + native_stacks(p.pid))
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGUSR1)
        time.sleep(2.0)
        p.kill()
        told.append("\n== the launcher's output\n" + "".join(p.communicate()[0].splitlines(True)[-120:]))
        for log in sorted((Path(out) / "logs").glob("*.log")):
            told.append(f"\n== {log.name}\n" + "".join(log.read_text().splitlines(True)[-40:]))
        pytest.fail(f"the launcher had not ended after {timeout:g} s:\n" + "".join(told))
