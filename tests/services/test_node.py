"""The service shell over real Zenoh sessions on loopback: with a run key, only messages that
carry its MAC reach a handler; a put on a wildcard never does; handlers run in spin(), one at a
time; a refused message is one rate-limited line and a count."""

import argparse
import logging
import os
import threading
import time

import pytest

from selfcal_core import se3
from services.cli.launch import free_port
from services.node import Node
from services.wire import codec, topics
from services.wire.proto import selfcal_v1_pb2 as pb
from services.wire.session import load_run_key, mac, make_run_key

zenoh = pytest.importorskip("zenoh")


def args(**kw):
    return argparse.Namespace(**{**dict(mode=None, connect=None, listen=None, zenoh_config=None,
                                        zenoh_credentials=None, multicast_scouting=False), **kw})


@pytest.fixture
def bus(tmp_path):
    port = free_port()
    key = make_run_key(str(tmp_path / "run.key"))
    nodes = []

    def node(name, run_key, listen=False):
        n = Node(name, "mac", args(listen=[f"tcp/127.0.0.1:{port}"]) if listen else
                 args(connect=[f"tcp/127.0.0.1:{port}"]), install_signals=False, run_key=run_key)
        nodes.append(n)
        return n

    yield node, key
    for n in nodes:
        n.close()


def test_only_messages_with_the_runs_mac_on_the_topics_own_key_are_handled(bus, caplog):
    node, key = bus
    verifier = node("verifier", key, listen=True)
    got = []
    verifier.subscribe("estimator/estimate", lambda m: got.append(m.action))
    verifier.ready()
    estimator, stranger = node("estimator", key), node("estimator", os.urandom(32))
    time.sleep(0.5)
    est = lambda k: pb.Estimate(action=k, T_world_base=codec.encode_pose(se3.IDENTITY))  # noqa: E731
    with caplog.at_level(logging.ERROR, logger="services.node"):
        stranger.publish("estimator/estimate", est(1))  # signed with another run's key
        estimator.session.put(topics.key("mac", "estimator/estimate"), est(2).SerializeToString())  # unsigned
        payload = est(3).SerializeToString()  # signed, but put on a wildcard that matches the topic
        estimator.session.put("selfcal/mac/**", payload, attachment=mac(key, "mac", "selfcal/mac/**", payload))
        for _ in range(20):
            stranger.publish("estimator/estimate", est(4))
        estimator.publish("estimator/estimate", est(5))
        assert verifier.spin(until=lambda: 5 in got, timeout=10.0)
        verifier.spin(timeout=0.5)
    assert got == [5]
    assert verifier.dropped == {"Estimate: unauthenticated": 22, "Estimate: not on the topic's own key selfcal/mac/"
                                "estimator/estimate": 1}
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and all("verifier: dropped Estimate on selfcal/mac/" in ln for ln in lines), lines


def test_a_run_key_readable_by_others_or_not_a_key_is_refused(tmp_path):
    path = tmp_path / "k"
    key = make_run_key(str(path))
    assert load_run_key(str(path)) == key and (path.stat().st_mode & 0o777) == 0o600
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        load_run_key(str(path))
    path.chmod(0o600)
    path.write_text("not hex\n")
    with pytest.raises(ValueError, match="expected 32 bytes in hex"):
        load_run_key(str(path))
    with pytest.raises(FileExistsError):
        make_run_key(str(path))  # an existing key is never overwritten
    assert len(key) == 32 and make_run_key(str(tmp_path / "k2")) != key  # a fresh key per run


# a recorder in its own process: what it got of robot/state (the seqs) once it has `n` or 30 s passed
SUBSCRIBER = """
import argparse, json, sys
from services.node import Node
connect, config, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
node = Node("recorder", "link", argparse.Namespace(mode="client", connect=[connect], listen=None, zenoh_config=config,
            zenoh_credentials=None, multicast_scouting=False), install_signals=False)
got = []
node.subscribe("robot/state", lambda m: got.append(m.seq))
node.ready()
node.spin(until=lambda: len(got) + node.dropped.get("lost on the way", 0) >= n, timeout=30.0)
print(json.dumps({"seqs": got, "dropped": node.dropped}), flush=True)
node.close()
"""


@pytest.mark.slow
@pytest.mark.parametrize("cache", [None, 100])
def test_a_link_that_breaks_loses_no_reliable_message(tmp_path, monkeypatch, cache):
    """The subscriber stopped for three of its 1 s leases: the hub closes its link, it comes
    back as a new one, and the messages sent meanwhile still reach it, in order, from the
    publisher's cache. (With a plain zenoh subscriber, 379 of the 1000 never arrived.) Those a
    cache too small no longer held are counted as lost, and the others arrive in order."""
    import json
    import signal
    import subprocess
    import sys

    import services.node

    if cache is not None:
        monkeypatch.setitem(services.node.CACHE_MESSAGES, "robot/state", cache)
    port = free_port()
    config = tmp_path / "lease.json5"
    config.write_text('{ transport: { link: { tx: { lease: 1000, keep_alive: 4 } } } }')
    hub = Node("launch", "link", args(mode="router", listen=[f"tcp/127.0.0.1:{port}"]), install_signals=False)
    driver = Node("driver", "link", args(mode="client", connect=[f"tcp/127.0.0.1:{port}"]), install_signals=False)
    changes = []
    hub.watch_alive(lambda service, alive: changes.append((service, alive)))
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, f"tcp/127.0.0.1:{port}", str(config), "1000"],
                           stdout=subprocess.PIPE, text=True, env=os.environ | {"PYTHONPATH": os.getcwd()})
    try:
        assert hub.spin(until=lambda: ("recorder", True) in changes, timeout=20.0)
        time.sleep(0.5)  # the subscription reaches the driver's session

        def send(seqs):
            for i in seqs:
                driver.publish("robot/state", pb.RobotStateBatch(seq=i, count=1, action=1, phase="slide"))
                time.sleep(0.004)

        send(range(0, 200))
        os.kill(sub.pid, signal.SIGSTOP)
        try:
            send(range(200, 800))  # 2.4 s, and a stop of 3 s in all: the hub's lease for it expires
            time.sleep(0.6)
        finally:
            os.kill(sub.pid, signal.SIGCONT)
        send(range(800, 1000))
        out, _ = sub.communicate(timeout=40)
        assert sub.returncode == 0, (sub.returncode, out)
    finally:
        sub.kill()
        hub.spin(timeout=0.5)
        driver.close()
        hub.close()
    got = json.loads(out)
    if cache is None:
        assert got["seqs"] == list(range(1000)) and got["dropped"] == {}, (len(got["seqs"]), got["dropped"])
    else:  # the 100 newest were still there when it asked; the ones before them were not
        seqs, lost = got["seqs"], got["dropped"].get("lost on the way", 0)
        assert seqs == sorted(set(seqs)) and seqs[:200] == list(range(200)) and seqs[-200:] == list(range(800, 1000))
        assert lost > 0 and len(seqs) + lost == 1000, (len(seqs), got["dropped"])
    # its link broke and came back (and it went at its end)
    assert changes[:3] == [("recorder", True), ("recorder", False), ("recorder", True)], changes


def test_a_session_that_does_not_close_is_left_with_the_stacks_logged(monkeypatch, caplog, capfd):
    """close() gives zenoh CLOSE_TIMEOUT: a session whose close hangs is left (the process exits
    without it) and every thread's stack goes to stderr, the service's log."""
    import services.node as node_mod

    node = Node("verifier", "close", args(listen=[f"tcp/127.0.0.1:{free_port()}"]), install_signals=False)
    real, release = node.session, threading.Event()

    class Stuck:
        def __getattr__(self, name):
            return getattr(real, name)

        def close(self):
            release.wait(30.0)

    monkeypatch.setattr(node_mod, "CLOSE_TIMEOUT", 0.5)
    node.session = Stuck()
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger="services.node"):
        assert node.close() is False
    assert 0.5 <= time.monotonic() - t0 < 5.0
    assert "did not close within 0.5 s" in caplog.text
    assert "in close" in capfd.readouterr().err  # the stuck thread's stack names where it is
    release.set()
    real.close()
    node.session = real
    with caplog.at_level(logging.INFO, logger="services.node"):
        assert node.close() is True  # a session that closes (again: closing twice is harmless)
    assert "verifier: closed in" in caplog.text
