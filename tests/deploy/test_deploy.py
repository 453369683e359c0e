"""deploy/: every Zenoh config opens real sessions on loopback (free ports, no multicast); the
secured router refuses a wrong password and drops SlideCommands that are not the planner's; the
systemd units start commands that selfcal's own parser accepts; the two-machine example runs
through the secured router."""

import argparse
import configparser
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from selfcal_core.types import SlideCommand
from services.cli import build_parser
from services.cli.launch import free_port
from services.node import Node
from services.wire import acl, codec
from services.wire.proto import selfcal_v1_pb2 as pb
from services.wire.session import zenoh_config

zenoh = pytest.importorskip("zenoh")

DEPLOY = os.path.join(os.path.dirname(__file__), "..", "..", "deploy")
SERVICES = ["launch", "recorder", "driver", "contact", "estimator", "verifier", "planner"]


def zargs(**kw):
    args = dict(mode=None, connect=None, listen=None, zenoh_config=None, zenoh_credentials=None,
                multicast_scouting=False)
    args.update(kw)
    return argparse.Namespace(**args)


def wait_until(cond, timeout=10.0):
    t_end = time.monotonic() + timeout
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.05)
    return cond()


@pytest.fixture
def secure(tmp_path):
    """deploy/secure with a fresh CA, router certificate and credentials."""
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed to make the test certificates (deploy/secure/make-certs.sh)")
    d = tmp_path / "secure"
    shutil.copytree(os.path.join(DEPLOY, "secure"), d)
    out = subprocess.run(["bash", str(d / "make-certs.sh"), str(d / "certs"), "localhost", "127.0.0.1"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    (d / "credentials.txt").write_text("".join(f"{u}:pw-{u}-{i}\n" for i, u in enumerate(SERVICES)))
    (d / "credentials.txt").chmod(0o600)
    return d


def test_plain_configs_carry_messages_through_the_router():
    port = free_port()
    router = zenoh.open(zenoh_config(zargs(zenoh_config=os.path.join(DEPLOY, "zenoh", "router.json5"),
                                           listen=[f"tcp/127.0.0.1:{port}"])))
    try:
        assert json.loads(zenoh_config(zargs(zenoh_config=os.path.join(DEPLOY, "zenoh", "router.json5"))).get_json(
            "mode")) == "router"
        client_conf = zenoh_config(zargs(zenoh_config=os.path.join(DEPLOY, "zenoh", "client.json5"),
                                         connect=[f"tcp/127.0.0.1:{port}"]))
        assert json.loads(client_conf.get_json("mode")) == "client"
        peer_conf = zenoh_config(zargs(zenoh_config=os.path.join(DEPLOY, "zenoh", "peer.json5"),
                                       connect=[f"tcp/127.0.0.1:{port}"]))
        assert json.loads(peer_conf.get_json("scouting/multicast/enabled")) is False
        client, peer = zenoh.open(client_conf), zenoh.open(peer_conf)
        got = []
        sub = client.declare_subscriber("selfcal/t/**", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        peer.put("selfcal/t/x", b"hello")
        assert wait_until(lambda: got == [b"hello"])
        sub.undeclare()
        client.close()
        peer.close()
    finally:
        router.close()


def test_secured_router_authenticates_and_only_the_planner_commands(secure):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = zenoh.open(zenoh_config(zargs(zenoh_config=str(secure / "router.json5"), listen=[endpoint])))
    client = dict(zenoh_config=str(secure / "client.json5"), connect=[endpoint],
                  zenoh_credentials=str(secure / "credentials.txt"))
    nodes = []
    try:
        driver = Node("driver", "acl", zargs(**client), install_signals=False)
        nodes.append(driver)
        got = []
        driver.subscribe("driver/command", lambda m: got.append(m.candidate))
        driver.subscribe("estimator/estimate", lambda m: got.append(("estimate", m.action)))
        driver.subscribe("verifier/verdict", lambda m: got.append(("verdict", m.action)))
        driver.ready()
        time.sleep(0.5)
        planner = Node("planner", "acl", zargs(**client), install_signals=False)
        estimator = Node("estimator", "acl", zargs(**client), install_signals=False)
        nodes += [planner, estimator]
        planner.ready()
        estimator.ready()
        cmd = SlideCommand(1, np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 0, 0, 1.0]),
                           0.12, 0.2, 0.08, 0.01)
        assert wait_until(lambda: {"driver", "planner", "estimator"} <= driver.alive())
        estimator.publish("driver/command", codec.encode_command(cmd, candidate=666))
        forged = codec.encode_command(cmd, candidate=667).SerializeToString()
        for key in ("selfcal/acl/driver/*", "selfcal/**", "selfcal/*/driver/command", "**"):  # wildcards
            estimator.session.put(key, forged)
        estimator.session.put("selfcal/acl/verifier/verdict", pb.Verdict(action=9, terminate=True).SerializeToString())
        planner.publish("driver/command", codec.encode_command(cmd, candidate=7))
        estimator.publish("estimator/estimate", pb.Estimate(action=3))
        assert driver.spin(until=lambda: len(got) == 2, timeout=10.0)
        driver.spin(timeout=0.5)
        # the estimator's commands and its forged verdict never arrived; its own Estimate did
        assert sorted(got, key=str) == sorted([7, ("estimate", 3)], key=str)
        # a wrong password, or a plain TCP connection, gets no session
        (secure / "wrong.txt").write_text("planner:not-the-password\n")
        with pytest.raises(ValueError, match="readable by others .* chmod 600"):
            zenoh_config(zargs(zenoh_credentials=str(secure / "wrong.txt")), "planner")
        (secure / "wrong.txt").chmod(0o600)
        with pytest.raises(Exception):
            Node("planner", "acl", zargs(**{**client, "zenoh_credentials": str(secure / "wrong.txt")}),
                 install_signals=False)
        with pytest.raises(ValueError, match="no line for user 'verifier'"):
            zenoh_config(zargs(zenoh_credentials=str(secure / "wrong.txt")), "verifier")
    finally:
        for n in nodes:
            n.close()
        router.close()


def test_the_routers_access_list_is_the_topic_tables():
    """Each key has one publisher: the committed list is what `python -m services.wire.acl` makes."""
    text = open(os.path.join(DEPLOY, "secure", "router.json5")).read()
    assert acl.block_of(text) == acl.access_control()
    rules = {r["id"]: r for r in acl.access_control()["rules"]}
    assert rules["planner publishes"]["key_exprs"] == ["selfcal/*/run/info", "selfcal/*/run/result",
                                                       "selfcal/*/run/scene", "selfcal/*/run/truth",
                                                       "selfcal/*/driver/command", "selfcal/*/planner/plan",
                                                       "selfcal/*/planner/candidates"]
    assert not [r for r in rules.values() if "put" in r["messages"] and "ingress" in r["flows"]
                and any("**" in k for k in r["key_exprs"])]


def test_config_paths_resolve_against_the_config_file(tmp_path, secure):
    conf = zenoh_config(zargs(zenoh_config=str(secure / "router.json5")))
    assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == str(secure / "certs" / "router.pem")
    (secure / "certs" / "router.pem").unlink()
    with pytest.raises(ValueError, match="listen_certificate .*router.pem does not exist"):
        zenoh_config(zargs(zenoh_config=str(secure / "router.json5")))


def _unit(path):
    p = configparser.ConfigParser(interpolation=None, strict=True)
    p.optionxform = str
    p.read(path)
    return p


def _env(path):
    out = {}
    for line in open(path):
        line = line.strip()
        if line and not line.startswith("#"):
            k, _, v = line.partition("=")
            out[k] = v
    return out


@pytest.mark.parametrize("unit,env", [("selfcal-router.service", "router.env"), ("selfcal-launch@.service", "robot.env"),
                                      ("selfcal-launch@.service", "gpu.env")])
def test_systemd_units_start_commands_selfcal_accepts(unit, env):
    u = _unit(os.path.join(DEPLOY, "systemd", unit))
    exec_start = u["Service"]["ExecStart"]
    if env:
        assert u["Service"]["EnvironmentFile"] == ("/etc/selfcal/%N.env" if "router" in unit else "/etc/selfcal/%i.env")
        values = _env(os.path.join(DEPLOY, "systemd", env))
        # systemd: ${VAR} is one word, $VAR splits on white space
        exec_start = re.sub(r"\$\{(\w+)\}", lambda m: shlex.quote(values[m.group(1)]), exec_start)
        exec_start = re.sub(r"\$(\w+)", lambda m: values[m.group(1)], exec_start)
    if unit.startswith("selfcal-launch"):
        assert u["Service"]["KillMode"] == "mixed"
    argv = shlex.split(exec_start)
    assert argv[0].endswith("/selfcal")
    args = build_parser().parse_args(argv[1:])
    # every file the unit names under /etc/selfcal is one of deploy/'s
    for path in (a for a in argv if a.startswith("/etc/selfcal/")):
        name = os.path.basename(path)
        if name == "run.key":  # made by the first launch of a run (README: copy it to the other host)
            continue
        assert os.path.isfile(os.path.join(DEPLOY, "secure", name)) or os.path.isfile(
            os.path.join(DEPLOY, "secure", name + ".example")), path
    if env == "robot.env":
        assert args.role == "driver,contact,recorder" and args.driver == "mujoco"
    elif env == "gpu.env":
        assert args.role == "estimator,verifier,planner" and args.device == "cuda"
    else:
        assert args.command == "router"


RUN = ["--object", "table", "--seed", "2", "--particles", "3000", "--set", "sdf.resolution=0.004"]


def selfcal(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


@pytest.mark.slow
def test_two_machines_meet_only_through_the_secured_router(tmp_path, secure):
    from tests.services.test_launch import read_mcap

    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = selfcal("router", "--zenoh-config", str(secure / "router.json5"), "--listen", endpoint)
    try:
        time.sleep(1.0)
        from services.wire.session import make_run_key

        make_run_key(str(tmp_path / "run.key"))  # made once, copied to both hosts
        common = [*RUN, "--max-actions", "2", "--run-id", "two", "--connect", endpoint, "--zenoh-config",
                  str(secure / "client.json5"), "--zenoh-credentials", str(secure / "credentials.txt"),
                  "--run-key", str(tmp_path / "run.key")]
        robot = selfcal("launch", *common, "--role", "driver,contact,recorder", "--out", str(tmp_path / "robot"))
        gpu = selfcal("launch", *common, "--role", "estimator,verifier,planner", "--out", str(tmp_path / "gpu"))
        log_gpu, _ = gpu.communicate(timeout=600)
        log_robot, _ = robot.communicate(timeout=120)
        assert gpu.returncode == 3, log_gpu  # two actions: not converged, and both launchers say so
        assert robot.returncode == 3, log_robot
        result = json.loads((tmp_path / "gpu" / "result.json").read_text())
        assert result["actions"] == 2
        counts, _ = read_mcap(tmp_path / "robot" / "run.mcap")  # recorded on the robot host
        assert counts["estimator/estimate"] == 2 and counts["driver/command"] == 2
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=20)
