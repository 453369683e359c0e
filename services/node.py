"""The shell every service shares: Zenoh flags in the zenoh-python examples' style, a session,
a liveliness token, typed publishers and subscribers, and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from typing import Callable

from . import topics
from .zenoh_args import add_zenoh_args

__all__ = ["Node", "add_zenoh_args", "zenoh_config"]

log = logging.getLogger(__name__)


# the config's file paths, resolved against the config file's folder when relative (zenoh would
# take them relative to wherever the service happens to be started)
_PATH_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
              "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
              "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file")


def credentials(path: str, user: str) -> str:
    """The password of `user` in a `user:password` file."""
    try:
        with open(path) as f:
            lines = [ln.strip() for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as exc:
        raise ValueError(f"--zenoh-credentials {path}: {exc.strerror}") from None
    for ln in lines:
        name, sep, password = ln.partition(":")
        if not sep:
            raise ValueError(f"--zenoh-credentials {path}: line {ln!r} is not user:password")
        if name == user:
            return password
    raise ValueError(f"--zenoh-credentials {path}: no line for user {user!r}")


def zenoh_config(args, user: str | None = None) -> "zenoh.Config":  # noqa: F821
    """A zenoh.Config from the flags. Without any, an isolated peer: no multicast scouting, listening
    on a free loopback port (peers of one machine find each other through --connect). With
    --zenoh-credentials, `user` (the service's name) authenticates with its password there."""
    import zenoh

    if getattr(args, "zenoh_config", None):
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            raise ValueError(f"--zenoh-config {args.zenoh_config}: {exc}") from None
        folder = os.path.dirname(os.path.abspath(args.zenoh_config))
        for k in _PATH_KEYS:
            value = json.loads(conf.get_json(k))
            if isinstance(value, str) and value and not os.path.isabs(value):
                value = os.path.join(folder, value)
                if not os.path.isfile(value):
                    raise ValueError(f"--zenoh-config {args.zenoh_config}: {k} {value} does not exist")
                conf.insert_json5(k, json.dumps(value))
    else:
        conf = zenoh.Config()
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if getattr(args, "mode", None):
        conf.insert_json5("mode", json.dumps(args.mode))
    if getattr(args, "connect", None):
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if getattr(args, "listen", None):
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if not getattr(args, "multicast_scouting", False):
        conf.insert_json5("scouting/multicast/enabled", "false")
    if getattr(args, "zenoh_credentials", None) and user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(credentials(args.zenoh_credentials, user)))
    return conf


class Node:
    """One service's Zenoh presence for one run. `publish(topic, msg)` serializes the message;
    `subscribe(topic, fn)` calls fn(msg) with the decoded message, and logs and drops a payload
    that does not decode, so one bad message never stops the service."""

    def __init__(self, name: str, run_id: str, args, install_signals: bool = True):
        import zenoh

        self.name, self.run_id = name, run_id
        self.session = zenoh.open(zenoh_config(args, name))
        self.stopped = threading.Event()
        self._publishers: dict[str, object] = {}
        self._keep: list[object] = []  # subscribers and tokens live as long as the node
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stopped.set())
        self._token = self.session.liveliness().declare_token(topics.alive_key(run_id, name))
        log.info("%s: up (zenoh id %s)", name, self.session.info.zid())

    def _publisher(self, topic: str):
        import zenoh

        if topic not in self._publishers:
            t = topics.TOPICS[topic]
            if t.reliable:
                kw = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            else:
                kw = dict(congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.BEST_EFFORT)
            self._publishers[topic] = self.session.declare_publisher(topics.key(self.run_id, topic), **kw)
        return self._publishers[topic]

    def publish(self, topic: str, msg) -> None:
        expected = topics.TOPICS[topic].message
        if not isinstance(msg, expected):
            raise TypeError(f"{topic}: expected a {expected.__name__}, got {type(msg).__name__}")
        self._publisher(topic).put(msg.SerializeToString())

    def subscribe(self, topic: str, fn: Callable[[object], None]) -> None:
        message = topics.TOPICS[topic].message

        def on_sample(sample):
            try:
                msg = message.FromString(sample.payload.to_bytes())
            except Exception as exc:  # a malformed payload: say what arrived, keep running
                log.error("%s: dropped a malformed %s on %s: %s", self.name, message.__name__, sample.key_expr, exc)
                return
            try:
                fn(msg)
            except Exception:
                log.exception("%s: handling %s on %s failed; message dropped", self.name, message.__name__,
                              sample.key_expr)

        self._keep.append(self.session.declare_subscriber(topics.key(self.run_id, topic), on_sample))

    def serve(self, topic: str, latest: Callable[[], object | None]) -> None:
        """Answer queries on the topic's key with latest() (the newest message, or nothing yet):
        a late subscriber gets the current state without waiting for the next update."""
        k = topics.key(self.run_id, topic)

        def on_query(query):
            msg = latest()
            if msg is not None:
                query.reply(k, msg.SerializeToString())

        self._keep.append(self.session.declare_queryable(k, on_query))

    def query(self, topic: str, timeout: float):
        """The newest message a `serve` of the topic answers with, or None within timeout (s)."""
        message, t_end = topics.TOPICS[topic].message, time.monotonic() + timeout
        while not self.stopped.is_set() and time.monotonic() < t_end:
            for reply in self.session.get(topics.key(self.run_id, topic), timeout=1.0):
                if reply.ok is not None:
                    return message.FromString(reply.ok.payload.to_bytes())
            time.sleep(0.1)
        return None

    def subscribe_raw(self, key_expr: str, fn: Callable[[object], None]) -> None:
        """fn(zenoh.Sample) for every sample on key_expr (the recorder)."""
        self._keep.append(self.session.declare_subscriber(key_expr, fn))

    def alive(self) -> set[str]:
        """Services of this run whose liveliness token is visible now."""
        head = topics.alive_key(self.run_id, "")
        return {str(r.ok.key_expr)[len(head):] for r in self.session.liveliness().get(head + "*", timeout=2.0)
                if r.ok is not None}

    def watch_alive(self, fn: Callable[[str, bool], None]) -> None:
        """fn(service, alive) whenever a service of this run appears or goes."""
        import zenoh

        head = topics.alive_key(self.run_id, "")

        def on(sample):
            fn(str(sample.key_expr)[len(head):], sample.kind == zenoh.SampleKind.PUT)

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

    def close(self) -> None:
        try:
            self._token.undeclare()
            for k in self._keep:
                k.undeclare()
            for p in self._publishers.values():
                p.undeclare()
        finally:
            self.session.close()
        log.info("%s: closed", self.name)
