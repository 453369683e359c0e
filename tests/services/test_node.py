"""The service shell over real Zenoh sessions on loopback: with a run key, only messages that
carry its MAC reach a handler; a put on a wildcard never does; handlers run in spin(), one at a
time; a refused message is one rate-limited line and a count."""

import argparse
import logging
import os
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
