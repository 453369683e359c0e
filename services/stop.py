"""SIGINT and SIGTERM as threading.Events, set from a thread rather than from a signal handler.

A Python signal handler runs on the main thread between two of its bytecodes, wherever that thread
is. One that calls `Event.set()` takes the event's lock, and deadlocks where the main thread holds
it already: inside a first handler's `set()` when a second signal comes (a recorder that got its
SIGTERMs in quick succession hung so, each new signal one more handler waiting on that lock). So
the Python handler does nothing; the signal's number goes to a pipe (`signal.set_wakeup_fd`,
written by the C-level handler), and a daemon thread that reads it sets the events."""

from __future__ import annotations

import os
import signal
import threading

__all__ = ["STOP_SIGNALS", "stop_on_signals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_events: list[threading.Event] = []
_events_lock = threading.Lock()


def stop_on_signals(event: threading.Event) -> None:
    """Set `event` on SIGINT or SIGTERM from now on. Call from the main thread (as signal.signal);
    any number of events, each set by every such signal."""
    with _events_lock:
        first = not _events
        _events.append(event)
    if not first:
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # the C handler must never block; a full pipe loses nothing we need
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    for sig in STOP_SIGNALS:
        signal.signal(sig, _noop)  # a Python-level handler, so that the C one writes the number
    threading.Thread(target=_watch, args=(read_fd,), name="stop-signals", daemon=True).start()


def _noop(signum, frame) -> None:
    pass


def _watch(read_fd: int) -> None:
    while True:
        numbers = os.read(read_fd, 512)
        if any(n in STOP_SIGNALS for n in numbers):
            with _events_lock:
                events = list(_events)
            for event in events:
                event.set()
