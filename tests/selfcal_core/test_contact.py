"""The contact detector on recorded synthetic streams: a hand at a fixed or slowly moving
posture, the sensor reading its weight, a bias, noise, and an external force profile."""

import numpy as np
import pytest

from selfcal_core.config import ContactConfig, RobotConfig
from selfcal_core.contact import ContactDetector
from selfcal_core.types import Outcome, RobotState
from selfcal_core.robot import RobotModel

RATE = 1000.0


@pytest.fixture(scope="module")
def robot():
    return RobotModel.load(RobotConfig())


def stream(robot, f_ext_ee, q=None, bias=(0.5, -0.8, 1.2, 0.01, -0.02, 0.0), noise=0.3, seed=0):
    """RobotState samples at 1 kHz: weight (from the URDF payload) + bias + noise + f_ext_ee
    ((K, 3) N, in the ee frame); q (K, nq) or fixed at the home posture."""
    rng = np.random.default_rng(seed)
    K = len(f_ext_ee)
    q = np.repeat(robot.q_neutral[None], K, axis=0) if q is None else q
    out = []
    for k in range(K):
        R, _ = robot.fk_rotation_translation(q[k])
        f_w = robot.payload_mass * (R.T @ np.array([0.0, 0.0, -9.81])) + f_ext_ee[k]
        wrench = np.concatenate([f_w, np.cross(robot.payload_com_ee, f_w)]) + np.asarray(bias)
        wrench[:3] += rng.normal(scale=noise, size=3)
        out.append(RobotState(k / RATE, q[k], np.zeros(robot.nq), np.zeros(robot.nq), wrench))
    return out


def run(det, samples, phases):
    """phases: list of (first sample index, phase name). Returns the contact state per sample."""
    starts = dict(phases)
    states = []
    for k, s in enumerate(samples):
        if k in starts:
            det.set_phase(starts[k])
        states.append(det.update(s))
    return np.array(states)


def test_noise_only_gives_no_contact_and_the_tare_removes_the_bias(robot):
    cfg = ContactConfig()
    f = np.zeros((3000, 3))
    # a bias above the threshold: without the tare it would read as contact
    samples = stream(robot, f, bias=(4.0, 0.0, 0.0, 0.0, 0.0, 0.0), noise=0.5)
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    states = run(det, samples, [(0, "tare"), (200, "approach")])
    assert not states.any()
    assert det.finish(Outcome.missed()).contact.sum() == 0
    untared = ContactDetector(robot, cfg)
    untared.begin(1, 0.01)
    assert run(untared, samples, [(0, "approach")]).any()


def test_step_is_detected_after_the_filter_and_debounce_delay(robot):
    cfg = ContactConfig()
    f = np.zeros((1500, 3))
    f[1000:, 2] = -10.0  # a 10 N push along -z_ee at t = 1 s
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    states = run(det, stream(robot, f), [(0, "tare"), (200, "approach")])
    onset = int(np.argmax(states))
    assert not states[:1000].any()
    # the low-pass reaches 3 N of 10 N after tau ln(10/7) = 11 ms, plus 8 ms of debouncing
    assert 1000 + 12 <= onset <= 1000 + 35, onset
    ev = det.finish(Outcome.touched())
    assert ev.contact.tolist() == [1] and np.allclose(ev.q[0], robot.q_neutral)


def test_ramp_is_detected_where_the_filtered_force_crosses_the_threshold(robot):
    cfg = ContactConfig()
    K = 2000
    f = np.zeros((K, 3))
    f[500:, 0] = np.linspace(0.0, 15.0, K - 500)  # 10 N/s from t = 0.5 s
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    states = run(det, stream(robot, f, noise=0.05), [(0, "tare"), (200, "approach")])
    onset = int(np.argmax(states))
    # 3 N at t = 0.8 s, the filter lags a ramp by tau = 30 ms, then 8 ms debounce
    expected = 500 + 300 + 30 + 8
    assert abs(onset - expected) <= 10, (onset, expected)


def test_chattering_contact_stays_one_contact_and_a_release_is_a_loss(robot):
    """Sliding contact that makes and breaks at 90 Hz (mean 5 N) is one contact; when the force
    goes away for good the detector reports the loss once."""
    cfg = ContactConfig()
    K = 3000
    t = np.arange(K) / RATE
    fz = np.where(np.sin(2 * np.pi * 90 * t) > 0, 10.0, 0.0)
    fz[:300] = 0.0
    fz[2500:] = 0.0
    f = np.stack([np.zeros(K), np.zeros(K), -fz], axis=1)
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    states = run(det, stream(robot, f), [(0, "tare"), (200, "approach"), (700, "slide")])
    assert states[400:2500].all()
    assert not states[2600:].any()
    ev = det.finish(Outcome.touched())
    assert ev.contact.tolist() == [1, 0]  # the touch, then the loss (the hand did not move)
    assert det.lost


def test_slide_events_are_spaced_by_the_tips_displacement(robot):
    """Events every 1 cm of tip travel, whatever the encoder noise adds to the path length."""
    cfg = ContactConfig()
    K = 4000
    q = np.repeat(robot.q_neutral[None], K, axis=0)
    q[1000:, 0] += np.linspace(0.0, 0.25, K - 1000)  # joint 1 turns: the tip moves on an arc
    q += np.random.default_rng(3).normal(scale=2e-4, size=q.shape)  # noise: 5 m of path length
    f = np.zeros((K, 3))
    f[600:, 2] = -5.0
    det = ContactDetector(robot, cfg)
    det.begin(2, 0.01)
    run(det, stream(robot, f, q=q), [(0, "tare"), (300, "approach"), (1000, "slide")])
    ev = det.finish(Outcome.touched())
    tips = np.stack([p + R @ robot.tip_ee for R, p in map(robot.fk_rotation_translation, ev.q)])
    steps = np.linalg.norm(np.diff(tips[1:], axis=0), axis=1)
    R0, p0 = robot.fk_rotation_translation(robot.q_neutral)
    R1, p1 = robot.fk_rotation_translation(robot.q_neutral + 0.25 * np.eye(robot.nq)[0])  # without noise
    chord = np.linalg.norm((p1 + R1 @ robot.tip_ee) - (p0 + R0 @ robot.tip_ee))
    assert ev.contact.tolist() == [1] * len(ev.contact)
    assert len(ev.contact) - 1 == int(chord / 0.01)  # one per full centimetre of the arc
    assert np.all(np.abs(steps - 0.01) < 0.0015), steps


def test_a_miss_reports_no_contact_over_the_last_stretch_of_the_approach(robot):
    cfg = ContactConfig(miss_window=0.05)
    K = 6000
    q = np.repeat(robot.q_neutral[None], K, axis=0)
    q[500:, 3] += np.linspace(0.0, 0.4, K - 500)  # the elbow opens: the tip travels ~15 cm
    det = ContactDetector(robot, cfg)
    det.begin(3, 0.01)
    run(det, stream(robot, np.zeros((K, 3)), q=q), [(0, "tare"), (500, "approach")])
    ev = det.finish(Outcome.missed())
    tips = np.stack([p + R @ robot.tip_ee for R, p in map(robot.fk_rotation_translation, ev.q)])
    R, p = robot.fk_rotation_translation(q[-1])
    end = p + R @ robot.tip_ee
    assert str(ev.outcome) == "missed" and ev.contact.sum() == 0
    assert len(ev.contact) >= 2
    assert np.all(np.linalg.norm(tips - end, axis=1) < 0.05 + 0.021)  # within the window (+ one spacing)
    assert np.all(np.linalg.norm(np.diff(tips, axis=0), axis=1) > 0.015)  # every 2 spacings


def test_overload_is_a_contact_at_once(robot):
    cfg = ContactConfig()
    f = np.zeros((800, 3))
    f[500:, 1] = 40.0  # a hit: the low-passed force would take ~40 ms to pass 30 N
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    states = run(det, stream(robot, f), [(0, "tare"), (200, "transit")])
    k = int(np.argmax(states))
    assert det.overload and det.collided
    assert k == 500  # at once: the limit acts on the raw force, without debounce or low-pass


def test_transit_tolerates_the_hands_inertia(robot):
    cfg = ContactConfig()
    f = np.zeros((1500, 3))
    f[500:1000, 0] = 5.0  # above the contact threshold, below the transit one
    det = ContactDetector(robot, cfg)
    det.begin(1, 0.01)
    assert not run(det, stream(robot, f), [(0, "tare"), (200, "transit")]).any()


def test_config_errors_quote_the_value():
    with pytest.raises(ValueError, match="contact.off_threshold = 5.0"):
        ContactConfig(off_threshold=5.0)
    with pytest.raises(ValueError, match="contact.force_limit"):
        ContactConfig(force_limit=2.0)
    with pytest.raises(ValueError, match="phase 'pressing'"):
        ContactDetector.__new__(ContactDetector).set_phase("pressing")


def test_a_collision_on_the_way_is_seen_from_the_unfiltered_force(robot):
    """In transit a hand pushed with 10 N is in contact after the 8 ms debounce, not after the
    low-pass has caught up (the filtered force passes 8 N only after ~50 ms); in the approach
    the filtered force decides, so its later onset shows the difference."""
    cfg = ContactConfig()
    f = np.zeros((600, 3))
    f[300:, 0] = 10.0
    samples = stream(robot, f, noise=0.3)
    onsets = {}
    for phase in ("transit", "approach"):
        det = ContactDetector(robot, cfg)
        det.begin(1, 0.01)
        states = run(det, samples, [(0, "tare"), (200, phase)])
        onsets[phase] = int(np.argmax(states)) - 300
    assert cfg.debounce_on * RATE - 2 <= onsets["transit"] <= cfg.debounce_on * RATE + 2
    # approach: the low-pass reaches the 3 N threshold after ~10 ms, plus the debounce
    assert onsets["approach"] > onsets["transit"] + 5


def test_joint_torque_source_sees_the_external_force_and_not_the_arms_inertia(robot):
    """The momentum observer against the rigid-body dynamics (pinocchio's RNEA, float64): an arm
    swinging through a joint trajectory with a constant 10 N push on the hand measures the push,
    where tau_J minus gravity alone is off by the inertial torques."""
    import pinocchio as pin

    cfg = ContactConfig(source="joint_torque")
    det = ContactDetector(robot, cfg)
    model, data = robot.model, robot.model.createData()
    f_env = np.array([0.0, 6.0, 8.0])  # N, the world on the hand, ee frame
    amp, w = 0.3, 2.0  # rad, rad/s
    naive, readings = [], []
    for k in range(1500):
        t = k / RATE
        q = robot.q_neutral + amp * np.sin(w * t) * np.ones(robot.nq)
        dq = amp * w * np.cos(w * t) * np.ones(robot.nq)
        ddq = -amp * w * w * np.sin(w * t) * np.ones(robot.nq)
        J = pin.computeFrameJacobian(model, data, q, robot.ee_frame_id, pin.ReferenceFrame.LOCAL)
        tau = pin.rnea(model, data, q, dq, ddq) - J[:3].T @ f_env  # M ddq + C dq + g = tau + J^T f
        s = RobotState(t, q, dq, tau, np.zeros(6))
        readings.append(det.external_wrench(s)[0][:3])
        g = pin.computeGeneralizedGravity(model, data, q)
        naive.append(np.linalg.lstsq(J.T, tau - g, rcond=None)[0][:3])
    err = np.abs(np.array(readings[200:]) + f_env).max()  # the reading is what the hand exerts: -f
    naive_err = np.abs(np.array(naive[200:]) + f_env).max()
    assert err < 0.2, err
    assert naive_err > 5 * err  # the inertia the observer accounts for is there to account for


def test_external_torque_source_maps_the_robots_estimate_to_the_hand(robot):
    """A Franka's own external-torque estimate (tau_ext_hat_filtered) needs no model of the arm's
    dynamics here: through the Jacobian alone, at any posture and speed, it is the push."""
    import pinocchio as pin

    cfg = ContactConfig(source="external_torque")
    det = ContactDetector(robot, cfg)
    assert det.on == cfg.torque_on_threshold and det.off == cfg.torque_off_threshold
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(3)
    for k in range(20):
        q = robot.q_neutral + rng.uniform(-0.4, 0.4, robot.nq)
        f_env = rng.normal(size=3) * 10.0  # N, the world on the hand, ee frame
        J = pin.computeFrameJacobian(model, data, q, robot.ee_frame_id, pin.ReferenceFrame.LOCAL)
        s = RobotState(k / RATE, q, rng.normal(size=robot.nq), J[:3].T @ f_env, np.zeros(6))
        np.testing.assert_allclose(det.external_wrench(s)[0][:3], -f_env, atol=2e-3)  # (the damping of the lstsq)


def test_joint_torque_offsets_are_tared_off_the_torques_at_any_posture(robot):
    """A constant offset on each joint torque sensor, tared at the start posture, reads as no force
    at another one near a singularity, where the same offset taken off the wrench instead would
    leave newtons (the false touches of the MuJoCo table's joint-torque runs, 5-15 cm in the air)."""
    import pinocchio as pin

    cfg = ContactConfig(source="joint_torque")
    det = ContactDetector(robot, cfg)
    model, data = robot.model, robot.model.createData()
    offset = np.random.default_rng(5).normal(scale=0.3, size=robot.nq)  # N m, as mujoco.torque_bias
    q_tare = robot.q_neutral
    q_far = robot.q_neutral.copy()
    q_far[3] = robot.q_upper[3] - 0.05  # the elbow nearly straight: the Jacobian near singular

    def still(q, t):
        return RobotState(t, q, np.zeros(robot.nq), pin.computeGeneralizedGravity(model, data, q) + offset, np.zeros(6))

    det.begin(1, 0.01)
    for k in range(100):  # standing before the tare: the observer settles on the offset
        det.update(still(q_tare, k / RATE))
    det.set_phase("tare")
    for k in range(100, 300):
        det.update(still(q_tare, k / RATE))
    det.set_phase("transit")
    for k in range(300, 800):
        det.update(still(q_far, k / RATE))
    assert det.force < 0.05, det.force
    assert not det.in_contact

    def wrench(q):  # the offset seen as a wrench at q, the hand on the world
        J = pin.computeFrameJacobian(model, data, q, robot.ee_frame_id, pin.ReferenceFrame.LOCAL)
        return -np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), J @ offset)

    assert np.linalg.norm((wrench(q_far) - wrench(q_tare))[:3]) > 1.0  # the offset was there to tare
