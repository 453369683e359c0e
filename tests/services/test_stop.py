"""services.stop: SIGTERM as an Event, safe against signals that come faster than a handler ends."""

import os
import signal
import subprocess
import sys
import time

STOPPING = """
import sys, threading
from services.stop import stop_on_signals
stopped = threading.Event()
stop_on_signals(stopped)
print("ready", flush=True)
while not stopped.wait(0.01):
    pass
print("stopped", flush=True)
sys.stdin.readline()  # until the signals have ended (the interpreter's shutdown restores their defaults)
"""


def test_a_flood_of_sigterms_stops_the_process_once_and_cleanly():
    """SIGTERMs sent back to back for half a second: the event is set, the main thread goes on to
    its end. (With `signal.signal(SIGTERM, lambda *_: stopped.set())` each signal that comes while
    a handler is inside Event.set runs another handler there, which waits on the lock the outer one
    holds: a recorder hung so; here that version ends in a RecursionError of nested handlers, or
    hangs.)"""
    p = subprocess.Popen([sys.executable, "-c", STOPPING], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=os.environ | {"PYTHONPATH": os.getcwd()})
    assert p.stdout.readline().strip() == "ready"
    t_end, sent = time.monotonic() + 0.5, 0
    while time.monotonic() < t_end and p.poll() is None:
        try:
            os.kill(p.pid, signal.SIGTERM)
            sent += 1
        except ProcessLookupError:
            break
    out, err = p.communicate("end\n", timeout=30)
    assert sent > 100
    assert p.returncode == 0 and out.strip() == "stopped", (p.returncode, out, err[-2000:])


def test_sigint_sets_every_registered_event():
    code = """
import os, signal, threading
from services.stop import stop_on_signals
a, b = threading.Event(), threading.Event()
stop_on_signals(a)
stop_on_signals(b)
os.kill(os.getpid(), signal.SIGINT)
print(a.wait(5), b.wait(5), flush=True)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                          env=os.environ | {"PYTHONPATH": os.getcwd()})
    assert done.stdout.split() == ["True", "True"], (done.stdout, done.stderr)
