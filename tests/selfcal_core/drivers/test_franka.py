"""The Franka driver against `selfcal sim-robot` (franky-sim, the libfranka protocol on
127.0.0.1 only, MuJoCo behind it, the table in its scene): the real driver's code path, from
franky's network connection to the joint-torque contact source. The simulator runs at the
robot's real time."""

import contextlib
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from selfcal_core import se3  # noqa: E402
from selfcal_core.config import ROBOT_PRESETS, load_config  # noqa: E402
from selfcal_core.drivers import DriverContext, make_driver  # noqa: E402
from selfcal_core.drivers.franka import FrankaError  # noqa: E402
from selfcal_core.environment import load_environment  # noqa: E402
from selfcal_core.robot import RobotModel  # noqa: E402
from selfcal_core.types import OutcomeKind, SlideCommand  # noqa: E402

# the table's default placement puts the robot's base at the height of its top: z = 0 in the base
# frame; in x it spans 0.15 to 1.35 m, in y -0.1 to 0.7 m
TOP_Z, EDGE_Y = 0.0, -0.1


def selfcal(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], **kwargs)


@contextlib.contextmanager
def sim_robot(tmp_path, *extra):
    """`selfcal sim-robot` (the table at its default placement); yields its truth file."""
    truth = tmp_path / "truth.json"
    proc = selfcal("sim-robot", "--object", "table", "--truth", str(truth), *extra, stdout=subprocess.PIPE,
                   stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert "connect with --driver franka" in line, line + proc.stdout.read()
        yield truth
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def fr3():
    # joint moves at 0.3 of the robot's dynamics (the default 0.1 is for a first run on a real cell)
    config = load_config(None, {**ROBOT_PRESETS["fr3"], "contact.source": "external_torque",
                                "franka.dynamics_factor": 0.3})
    return config, RobotModel.load(config.robot), load_environment([("table", se3.IDENTITY)])


def tip_of(robot, q):
    R, p = robot.fk_rotation_translation(q)
    return p + R @ robot.tip_ee


def test_a_touch_on_the_table_and_a_slide_towards_its_edge(fr3, tmp_path):
    config, robot, env = fr3
    with sim_robot(tmp_path) as truth:
        driver = make_driver("franka", DriverContext(robot, env, config, robot_ip="127.0.0.1"))
        try:
            r = np.array([0.5, EDGE_Y + 0.04, TOP_Z])
            cmd = SlideCommand(1, r, np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0]), robot.T_base_home[3:],
                               0.08, 0.1, 0.08, 0.01)
            events = driver.execute(cmd)
            q_end = driver.arm.q().copy()
            driver.go_home()
            q_home = driver.arm.q().copy()
        finally:
            driver.close()
        true_peak = json.loads(truth.read_text())["max_true_contact_force_n"]
    assert events.outcome.kind == OutcomeKind.TOUCHED, events.outcome
    tips = np.stack([tip_of(robot, q) for q in events.q])
    assert events.contact[0] == 1 and abs(tips[0, 2] - TOP_Z) < 0.003, tips[0]
    touching = tips[events.contact == 1]
    assert np.all(np.abs(touching[:, 2] - TOP_Z) < 0.003), touching
    # the slide keeps contact on the top, then reports a loss towards the edge (in franky-sim it
    # comes 2-3 cm early: the pressing force measured there is about half the commanded one)
    assert events.contact[-1] == 0 and events.contact[:-1].sum() >= 2, events.contact
    assert tips[-1, 1] < tips[0, 1] - 0.01, tips
    # after the action the arm waits at its start, for a next one that may go on from there
    assert np.linalg.norm(tip_of(robot, q_end) - (r + cmd.standoff * cmd.n_base)) < 0.02, tip_of(robot, q_end)
    assert np.max(np.abs(q_home - robot.q_neutral)) < 0.02  # and goes home from there
    assert true_peak < config.contact.force_limit, true_peak


def test_a_touch_commanded_inside_the_table_stops_on_it_under_the_force_limit(fr3, tmp_path):
    """An estimate 10 cm off: the command's start pose lies 2 cm inside the table's top, so the
    hand meets the top on its way there (the slow last part of the transit). The driver must stop
    on it, the truth's peak under the force limit, observe the hit, and back out home."""
    config, robot, env = fr3
    r = np.array([0.5, 0.2, TOP_Z - 0.10])
    cmd = SlideCommand(1, r, np.array([0.0, 0.0, 1.0]), np.array([-1.0, 0.0, 0.0]), robot.T_base_home[3:], 0.08,
                       0.1, 0.03, 0.01)
    with sim_robot(tmp_path) as truth:
        driver = make_driver("franka", DriverContext(robot, env, config, robot_ip="127.0.0.1"))
        try:
            events = driver.execute(cmd)
            q_end = driver.arm.q().copy()
        finally:
            driver.close()
        true_peak = json.loads(truth.read_text())["max_true_contact_force_n"]
    assert str(events.outcome) == "aborted: contact on the way to the start", events.outcome
    assert events.contact[-1] == 1  # the hit itself is observed, on the top
    assert abs(tip_of(robot, events.q[-1])[2] - TOP_Z) < 0.003, tip_of(robot, events.q[-1])
    assert np.max(np.abs(q_end - robot.q_neutral)) < 0.02  # backed out and home
    assert 1.0 < true_peak < config.contact.force_limit, true_peak


def test_a_robot_in_a_reflex_is_refused(fr3, tmp_path):
    config, robot, env = fr3
    with sim_robot(tmp_path, "--fault", "reflex"):
        with pytest.raises(FrankaError, match="in mode Reflex.*does not move a robot in an error state"):
            make_driver("franka", DriverContext(robot, env, config, robot_ip="127.0.0.1"))


def test_no_robot_at_the_address_is_refused(fr3):
    config, robot, env = fr3
    t0 = time.monotonic()
    with pytest.raises(FrankaError, match="cannot reach the Franka's FCI at 127.0.0.1"):
        make_driver("franka", DriverContext(robot, env, config, robot_ip="127.0.0.1"))
    assert time.monotonic() - t0 < 30


def test_a_wrist_sensor_source_and_fast_motions_are_refused_before_connecting(fr3):
    config, robot, env = fr3
    for key, value, message in (("contact.source", "wrench", "no wrist sensor"),
                                ("mujoco.transit_speed", 0.5, "mujoco.transit_speed = 0.5")):
        with pytest.raises(FrankaError, match=message):
            make_driver("franka", DriverContext(robot, env, config.replace(**{key: value}), robot_ip="127.0.0.1"))


def test_the_driver_needs_an_address(fr3):
    config, robot, env = fr3
    with pytest.raises(FrankaError, match="--robot-ip"):
        make_driver("franka", DriverContext(robot, env, config))


def test_sigterm_mid_slide_leaves_the_arm_stopped_where_it_started(fr3, tmp_path):
    """`selfcal calibrate --driver franka` as a user runs it, SIGTERM while the hand slides on the
    table: the action is cut short, the arm backs off the table, goes home and then back to the
    pose it started in, at rest; result.json says interrupted."""
    import franky
    from franky_sim import DEFAULT_INITIAL_JOINT_POS

    config, robot, env = fr3
    out = tmp_path / "run"
    with sim_robot(tmp_path) as truth:
        q_start = np.array(DEFAULT_INITIAL_JOINT_POS)  # where franky-sim starts its arm
        # a tape measure's guess of the base, +-3 cm: the first transit is not slowed by a 15 cm spread
        proc = selfcal("calibrate", "--driver", "franka", "--robot-ip", "127.0.0.1", "--object", "table",
                       "--initial-guess", "-0.74", "-0.31", "0.75", "0", "0", "0.02", "--initial-error", "0.03", "0.05",
                       "--particles", "2000", "--set",
                       "sdf.resolution=0.004", "--set", "franka.dynamics_factor=0.3", "--max-actions", "3", "--yes", "--quiet", "--out", str(out),
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and proc.poll() is None:
                if json.loads(truth.read_text())["max_true_contact_force_n"] > 1.0:
                    break  # the first touch: the slide follows after the 0.2 s press
                time.sleep(0.05)
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
        printed = proc.stdout.read()
        probe = franky.Robot("127.0.0.1", realtime_config=franky.RealtimeConfig.Ignore)
        state = probe.state
        q_end, dq_end = np.array(state.q), np.array(state.dq)
        true_peak = json.loads(truth.read_text())["max_true_contact_force_n"]
    assert rc == 130, printed
    result = json.loads((out / "result.json").read_text())
    assert result["stop_reason"] == "interrupted" and result["truth"] is None and result["translation_error_m"] is None
    # franky-sim's arm lags a joint motion's trajectory, and where the motion ends it is held: up to
    # 0.03 rad short of the target on joints 2 and 4 at franka.dynamics_factor 0.3 (0.038 rad on
    # joint 6 after the first touch that actions.rate_among = 4 chooses)
    assert np.max(np.abs(q_end - q_start)) < 0.03, (q_end, q_start)
    assert np.max(np.abs(dq_end)) < 0.01, dq_end
    assert true_peak < config.contact.force_limit, true_peak
