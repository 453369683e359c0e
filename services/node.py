"""The shell every service shares: Zenoh flags in the zenoh-python examples' style, a session,
typed publishers and subscribers, one event loop, a liveliness token, and a clean stop on
SIGINT/SIGTERM.

A reliable topic's messages survive a broken link: its publisher keeps the last ones
(`CACHE_MESSAGES`) and says its newest message's number every `HEARTBEAT`, and its subscribers
ask for the ones they missed once they are back (zenoh-ext's advanced publisher and subscriber).
A link breaks when a process goes quiet for zenoh's lease (10 s: stopped, swapping, starved);
the client reconnects, but without this what was sent meanwhile was gone.

Every service has the same life: build the node and subscribe (configure), `ready()` (declare
liveliness: others may now count on it), then `spin()`: the messages that arrived, decoded, are
handled one at a time on the main thread, in arrival order. Zenoh's callbacks only decode and
queue, so handlers need no locks."""

from __future__ import annotations

import faulthandler
import hmac
import logging
import queue
import sys
import threading
import time
from typing import Callable

from .stop import stop_on_signals
from .wire import topics
from .wire.session import mac, zenoh_config

__all__ = ["Node"]

log = logging.getLogger(__name__)

DROP_LOG_PERIOD = 5.0  # s: a message dropped for the same cause is logged at most this often
# messages a reliable topic's publisher keeps for subscribers that missed them: a link is down for
# the lease and a reconnection, ~15 s, and the simulator streams ~100 robot/state batches a second
CACHE_MESSAGES = {"robot/state": 4000}
CACHE_DEFAULT = 100
HEARTBEAT = 0.5  # s between a reliable publisher's "my last message is number n" (a lost tail shows)
CLOSE_TIMEOUT = 5.0  # s closing the session may take; a process that stops must not hang on its transport


class Node:
    """One service's Zenoh presence for one run. `publish(topic, msg)` serializes the message;
    `subscribe(topic, fn)` has `spin` call fn(msg) with the decoded message. A payload that does
    not decode is logged and dropped, and so is a message whose handler raises: one bad message
    never stops the service."""

    def __init__(self, name: str, run_id: str, args, install_signals: bool = True, run_key: bytes | None = None):
        import zenoh

        self.name, self.run_id, self.run_key = name, run_id, run_key
        self.session = zenoh.open(zenoh_config(args, name))
        self.stopped = threading.Event()
        self._publishers: dict[str, object] = {}
        self._keep: list[object] = []  # subscribers and tokens live as long as the node
        self._inbox: queue.Queue = queue.Queue()  # (handler, message, what) for spin()
        self._token = None
        self.dropped: dict[str, int] = {}  # cause -> messages dropped for it
        self._drop_logged: dict[str, tuple[float, int]] = {}  # cause -> (last logged, count then)
        self._drop_lock = threading.Lock()  # zenoh's threads drop undecodable payloads too
        if install_signals:
            stop_on_signals(self.stopped)
        log.info("%s: session open (zenoh id %s)", name, self.session.info.zid())

    def ready(self) -> None:
        """Declare this service's liveliness token: it subscribes and can act from now on."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(topics.alive_key(self.run_id, self.name))
            log.info("%s: ready", self.name)

    def spin(self, until: Callable[[], bool] | None = None, timeout: float | None = None,
             idle: Callable[[], None] | None = None, idle_period: float = 0.2) -> bool:
        """Handle queued messages on this thread until the node is stopped, until() holds
        (checked after each message) or timeout (s) passes; idle() every idle_period (s) without
        a message. Returns whether until() held."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while not self.stopped.is_set():
            if until is not None and until():
                return True
            wait = idle_period if t_end is None else min(idle_period, t_end - time.monotonic())
            if wait <= 0:
                return False
            try:
                item = self._inbox.get(timeout=wait)
            except queue.Empty:
                if idle is not None:
                    idle()
                continue
            self._handle(*item)
        return until is not None and until()

    def drain(self) -> None:
        """Handle what is queued now (after a stop: the last messages that arrived)."""
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            self._handle(*item)

    def _handle(self, fn, msg, what: str) -> None:
        try:
            fn(msg)
        except ValueError as exc:  # a message whose values a handler refuses: one line, rate-limited
            self.drop(what, str(exc))
        except Exception:
            log.exception("%s: handling %s failed; message dropped", self.name, what)
            self.drop(what, "handler failed")

    def drop(self, what: str, why: str) -> None:
        """Count a dropped message; log one line per cause at most every DROP_LOG_PERIOD s."""
        cause = what.split(" on ")[0] + ": " + why.split(":")[0]
        with self._drop_lock:
            n = self.dropped[cause] = self.dropped.get(cause, 0) + 1
            last, n_then = self._drop_logged.get(cause, (float("-inf"), 0))
            now = time.monotonic()
            if now - last < DROP_LOG_PERIOD:
                return
            self._drop_logged[cause] = (now, n)
        more = f" ({n - n_then - 1} more since)" if n - n_then > 1 else ""
        log.error("%s: dropped %s: %s%s", self.name, what, why, more)

    def _publisher(self, topic: str):
        import zenoh
        import zenoh.ext

        if topic not in self._publishers:
            key = topics.key(self.run_id, topic)
            if topics.TOPICS[topic].reliable:
                self._publishers[topic] = zenoh.ext.declare_advanced_publisher(
                    self.session, key, congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                    cache=zenoh.ext.CacheConfig(CACHE_MESSAGES.get(topic, CACHE_DEFAULT)),
                    sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=HEARTBEAT))
            else:
                self._publishers[topic] = self.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.BEST_EFFORT)
        return self._publishers[topic]

    def publish(self, topic: str, msg) -> None:
        expected = topics.TOPICS[topic].message
        if not isinstance(msg, expected):
            raise TypeError(f"{topic}: expected a {expected.__name__}, got {type(msg).__name__}")
        payload = msg.SerializeToString()
        self._publisher(topic).put(payload, attachment=self._sign(topics.key(self.run_id, topic), payload))

    def _sign(self, key_expr: str, payload: bytes) -> bytes | None:
        return None if self.run_key is None else mac(self.run_key, self.run_id, key_expr, payload)

    def _authentic(self, key_expr: str, payload: bytes, attachment) -> bool:
        """With a run key: the message carries its MAC over these bytes, this key and this run."""
        if self.run_key is None:
            return True
        return attachment is not None and hmac.compare_digest(attachment.to_bytes(), self._sign(key_expr, payload))

    def subscribe(self, topic: str, fn: Callable[[object], None]) -> None:
        message, k = topics.TOPICS[topic].message, topics.key(self.run_id, topic)

        def on_sample(sample):
            what, payload = f"{message.__name__} on {sample.key_expr}", sample.payload.to_bytes()
            if str(sample.key_expr) != k:  # put on a wildcard (selfcal/**) that matches the topic
                self.drop(what, f"not on the topic's own key {k}")
                return
            if not self._authentic(k, payload, sample.attachment):
                self.drop(what, "unauthenticated: no valid MAC of this run's key")
                return
            try:
                msg = message.FromString(payload)
            except Exception as exc:  # a malformed payload: say what arrived, keep running
                self.drop(what, f"malformed: {exc}")
                return
            self._inbox.put((fn, msg, f"{message.__name__} on {sample.key_expr}"))

        self._declare_subscriber(k, on_sample, recover=topics.TOPICS[topic].reliable)

    def _declare_subscriber(self, key_expr: str, on_sample, recover: bool) -> None:
        """A subscriber; with `recover`, one that gets back from their publishers' caches the
        messages a broken link lost (in order: later ones wait for them), and logs and counts
        those that were no longer there."""
        import zenoh.ext

        if not recover:
            self._keep.append(self.session.declare_subscriber(key_expr, on_sample))
            return
        sub = zenoh.ext.declare_advanced_subscriber(self.session, key_expr, on_sample,
                                                    recovery=zenoh.ext.RecoveryConfig(heartbeat=True))

        def on_miss(miss):
            with self._drop_lock:
                self.dropped["lost on the way"] = self.dropped.get("lost on the way", 0) + miss.nb
            log.error("%s: %d messages on %s from %s were lost on the way and are no longer in their publisher's "
                      "cache", self.name, miss.nb, key_expr, miss.source)

        self._keep += [sub.sample_miss_listener(on_miss), sub]  # the listener goes first at close

    def serve(self, topic: str, latest: Callable[[], object | None]) -> None:
        """Answer queries on the topic's key with latest() (the newest message, or nothing yet):
        a late subscriber gets the current state without waiting for the next update."""
        k = topics.key(self.run_id, topic)

        def on_query(query):
            msg = latest()
            if msg is not None:
                payload = msg.SerializeToString()
                query.reply(k, payload, attachment=self._sign(k, payload))

        self._keep.append(self.session.declare_queryable(k, on_query))

    def query(self, topic: str, timeout: float):
        """The newest message a `serve` of the topic answers with, or None within timeout (s)."""
        message, t_end = topics.TOPICS[topic].message, time.monotonic() + timeout
        while not self.stopped.is_set() and time.monotonic() < t_end:
            k = topics.key(self.run_id, topic)
            for reply in self.session.get(k, timeout=1.0):
                if reply.ok is not None:
                    payload = reply.ok.payload.to_bytes()
                    if str(reply.ok.key_expr) == k and self._authentic(k, payload, reply.ok.attachment):
                        return message.FromString(payload)
                    self.drop(f"a reply on {reply.ok.key_expr}", "not authentic or not on the topic's key")
            time.sleep(0.1)
        return None

    def subscribe_raw(self, key_expr: str, fn: Callable[[tuple[str, bytes, int]], None]) -> None:
        """fn((key, payload bytes, arrival time ns)) for every authentic sample on key_expr (the
        recorder)."""
        def on_sample(sample):
            k, payload = str(sample.key_expr), sample.payload.to_bytes()
            if not self._authentic(k, payload, sample.attachment):
                self.drop(f"a message on {k}", "unauthenticated: no valid MAC of this run's key")
                return
            self._inbox.put((fn, (k, payload, time.time_ns()), key_expr))

        self._declare_subscriber(key_expr, on_sample, recover=True)

    def alive(self) -> set[str]:
        """Services of this run whose liveliness token is visible now."""
        head = topics.alive_key(self.run_id, "")
        return {str(r.ok.key_expr)[len(head):] for r in self.session.liveliness().get(head + "*", timeout=2.0)
                if r.ok is not None}

    def watch_alive(self, fn: Callable[[str, bool], None]) -> None:
        """fn(service, alive), through spin(), whenever a service of this run appears or goes."""
        import zenoh

        head = topics.alive_key(self.run_id, "")

        def on(sample):
            change = (str(sample.key_expr)[len(head):], sample.kind == zenoh.SampleKind.PUT)
            self._inbox.put((lambda c: fn(*c), change, "a liveliness change"))

        self._keep.append(self.session.liveliness().declare_subscriber(head + "*", on, history=True))

    def wait_for(self, services, timeout: float) -> set[str]:
        """Wait until all services are alive; returns those still missing at the timeout."""
        want, t_end = set(services), time.monotonic() + timeout
        while not self.stopped.is_set():
            missing = want - self.alive()
            if not missing or time.monotonic() > t_end:
                return missing
            time.sleep(0.1)
        return want

    def close(self) -> bool:
        """Undeclare everything and close the session, on a thread of its own: whether that ended
        within CLOSE_TIMEOUT. If not, the session is left open (and its stacks logged) for the
        process to exit without it (`os._exit`: interpreter shutdown would wait on it again)."""
        def undeclare():
            try:
                if self._token is not None:
                    self._token.undeclare()
                for k in self._keep:
                    k.undeclare()
                for p in self._publishers.values():
                    p.undeclare()
            finally:
                self.session.close()

        t0 = time.monotonic()
        closing = threading.Thread(target=undeclare, name="zenoh-close", daemon=True)
        closing.start()
        closing.join(CLOSE_TIMEOUT)
        if closing.is_alive():
            log.error("%s: the zenoh session did not close within %g s; leaving it (every thread's stack follows)",
                      self.name, CLOSE_TIMEOUT)
            faulthandler.dump_traceback(file=sys.__stderr__, all_threads=True)  # fd 2, as the CLI's on SIGUSR1
            return False
        dropped = ", ".join(f"{n} x {cause}" for cause, n in sorted(self.dropped.items()))
        log.info("%s: closed in %.2f s%s", self.name, time.monotonic() - t0, f"; dropped {dropped}" if dropped else "")
        return True
