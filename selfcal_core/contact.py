"""The contact detector (Section V-A): from the robot's raw stream -- joint angles and the wrist
force/torque sensor at a fixed rate -- decide when the hand touches, and turn one action into the
observation Z_t = {(q_j, c_j)}: the touch, then samples at fixed distances of the hand's travel
along the slide, in contact or not.

Two sources of the external force (`contact.source`):
- "wrench", a wrist force/torque sensor: it reads the hand's weight plus what the world does to
  it, plus a bias that drifts. The weight is removed with the known payload and the hand's
  orientation from forward kinematics.
- "joint_torque", the measured joint torques (a Franka has no wrist sensor): a generalized-
  momentum observer (De Luca's, as the Franka's own estimate) turns tau_J and the arm's model
  (pinocchio, the URDF with the hand's inertia) into the external joint torques without
  differentiating dq: r = K_O (M(q) dq - int(tau_J + C^T dq - g + r) dt - p_0), a first-order
  filter of tau_ext with time constant 1/K_O, inertia and Coriolis accounted for. r is J^T of
  the wrench the world exerts on the hand; the damped least squares through the ee frame's
  Jacobian gives it.
- "external_torque", the robot's own estimate of the external joint torques (a Franka's
  tau_ext_hat_filtered, from its identified dynamics at 1 kHz in the controller): through the
  same Jacobian, with no model of the arm's dynamics on this side.
Either way, the bias is removed by averaging free-space samples at the start of each action
("tare"), in the reading's own space: a joint torque sensor's offset is a constant torque, whose
wrench at the hand changes with the posture (tens of newtons near a singularity), so it is taken
off the joint torques before the Jacobian, not off the wrench after it. What remains is low-pass
filtered (sliding contact chatters), compared with a threshold with hysteresis (per source:
`ContactConfig.thresholds`), and the state only changes once the new one has persisted
(debouncing)."""

from __future__ import annotations

import math

import numpy as np

from .config import ContactConfig
from .robot import RobotModel
from .types import ContactEvents, Outcome, RobotState

__all__ = ["PHASES", "ContactDetector", "ContactStream"]

# What the driver is doing; the detector only emits events in "transit" (an unexpected
# collision), "approach" (the touch, or a miss) and "slide".
PHASES = ("idle", "tare", "transit", "approach", "slide", "retract")

# the momentum observer of the joint-torque source: K_O (1/s), and the longest gap between two
# samples (s) it integrates over (four of the Franka driver's 5 ms periods); after a longer one it
# starts again from rest, since the torques between are unknown
_OBSERVER_GAIN = 100.0
_OBSERVER_GAP = 0.02


def _norm3(v: np.ndarray) -> float:
    """|v[:3]|. The detector takes four such norms a sample, at 1 kHz: np.linalg.norm costs
    five times as much on three numbers."""
    return math.hypot(v[0], v[1], v[2])


class ContactDetector:
    """One instance per driver (or contact service). Per action: `begin`, then `set_phase` and
    `update` for every sample, then `finish` for the action's ContactEvents."""

    def __init__(self, robot: RobotModel, config: ContactConfig):
        self.robot, self.config = robot, config
        self.mass = robot.payload_mass if config.payload_mass < 0 else config.payload_mass
        self.com_ee = np.asarray(config.payload_com_ee if config.payload_com_ee else robot.payload_com_ee, dtype=float)
        self.g_base = np.asarray(config.gravity_base, dtype=np.float64)
        self.on, self.off, self.transit = config.thresholds()
        self._dynamics = None
        if config.source in ("joint_torque", "external_torque"):
            robot.model.gravity.linear = self.g_base
            self._dynamics = robot.model.createData()
            self._observer: tuple[float, np.ndarray, np.ndarray] | None = None  # (stamp, p_0 + integral, r)
            self.mass = 0.0  # the model's gravity torques (or the robot's estimate) hold the hand's weight
        # (6, 3): the payload's weight wrench at the hand (f, c x f) is this times g in the ee frame
        c = self.com_ee
        self._weight_of_g = self.mass * np.vstack([np.eye(3), [[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]],
                                                                [-c[1], c[0], 0.0]]])
        # the reading's offset (the wrench, or the external joint torques), kept until the next tare
        self.bias = np.zeros(robot.nq if self._dynamics is not None else 6)
        self.force = 0.0  # filtered external force magnitude (N)
        self.max_force = 0.0  # over this detector's life, tares excluded
        self.last_peak = 0.0  # N, the larger of the filtered and unfiltered force of the last sample
        self.begin(0, 0.01)

    def begin(self, action: int, event_spacing: float) -> None:
        self.action, self.spacing = action, float(event_spacing)
        self.phase = "idle"
        self.in_contact = False
        self._filtered = np.zeros(6)
        self._pending = 0.0  # how long the raw state has disagreed with the detected one (s)
        self._last_stamp: float | None = None
        self._tare: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._c: list[int] = []
        self._last_tip: np.ndarray | None = None  # where the travel is measured from
        self._travel_base = 0.0  # travel already done at _last_tip
        self._next_event = 0.0
        self._approach: list[tuple[float, np.ndarray]] = []  # (travel, q) every 2 spacings down
        self.touched = False
        self.collided = False  # a contact during transit
        self.lost = False  # contact lost during the slide
        self.overload = False  # the external force exceeded contact.force_limit
        self.peak_force = 0.0  # the unfiltered force that tripped the limit (N)

    def set_phase(self, phase: str) -> None:
        if phase not in PHASES:
            raise ValueError(f"phase {phase!r}: expected one of {PHASES}")
        if self.phase == "tare" and phase != "tare" and self._tare:
            self.bias = np.mean(self._tare, axis=0)
            self._filtered[:] = 0.0
            self.in_contact, self._pending = False, 0.0
        self.phase = phase
        self._tare = []
        self._last_tip, self._travel_base = None, 0.0
        self._next_event = self.spacing

    def _external_torques(self, s: RobotState) -> np.ndarray:
        """(nq,) N m, the external joint torques: the momentum observer's r, or the robot's own
        estimate (s.tau of the "external_torque" source)."""
        import pinocchio as pin

        if self.config.source == "external_torque":
            return np.asarray(s.tau, dtype=np.float64)
        model, data = self.robot.model, self._dynamics
        q, dq = np.asarray(s.q, dtype=np.float64), np.asarray(s.dq, dtype=np.float64)
        pin.crba(model, data, q)
        M = np.triu(data.M) + np.triu(data.M, 1).T
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        p = M @ dq
        if self._observer is None or not 0.0 < s.stamp - self._observer[0] <= _OBSERVER_GAP:
            acc, r = p.copy(), np.zeros_like(p)  # (re)start from rest: the stream had a gap
        else:
            stamp, acc, r = self._observer
            acc = acc + (np.asarray(s.tau, dtype=np.float64) + C.T @ dq - g + r) * (s.stamp - stamp)
            r = _OBSERVER_GAIN * (p - acc)
        self._observer = (s.stamp, acc, r)
        return r

    def _reading(self, s: RobotState, R: np.ndarray) -> np.ndarray:
        """The reading the bias is taken off, in its own space: the external joint torques (nq,),
        or the wrist wrench less the payload's weight at the hand's orientation R_base_ee (6,)."""
        if self._dynamics is not None:
            return self._external_torques(s)
        return np.asarray(s.wrench_ee, dtype=np.float64) - self._weight_of_g @ (self.g_base @ R)  # (R^T g)

    def _wrench(self, tared: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(6,) a tared reading as the external wrench on the hand (ee frame, at its origin). From
        external joint torques r: the wrench the hand exerts on the world, -(J J^T + eps)^-1 J r."""
        if self._dynamics is None:
            return tared
        import pinocchio as pin

        J = pin.computeFrameJacobian(self.robot.model, self._dynamics, np.asarray(q, dtype=np.float64),
                                     self.robot.ee_frame_id, pin.ReferenceFrame.LOCAL)
        return -np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), J @ tared)

    def _measure(self, s: RobotState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(the reading before the tare, the external wrench, R_base_ee, p_base_ee) of a sample."""
        R, p = self.robot.fk_rotation_translation(s.q)
        reading = self._reading(s, R)
        return reading, self._wrench(reading - self.bias, s.q), R, p

    def external_wrench(self, s: RobotState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((6,) unfiltered external wrench on the hand in the ee frame, R_base_ee, p_base_ee):
        the reading, less the payload's weight, less the bias."""
        return self._measure(s)[1:]

    def update(self, s: RobotState) -> bool:
        """Feed one sample; returns the detected contact state."""
        cfg = self.config
        reading, w, R, p = self._measure(s)
        if self.phase == "tare":
            self._tare.append(reading)
        dt = 0.0 if self._last_stamp is None else max(0.0, s.stamp - self._last_stamp)
        self._last_stamp = s.stamp
        if dt > 0:
            self._filtered += (dt / (cfg.lowpass_tau + dt)) * (w - self._filtered)
        self.force = _norm3(self._filtered)
        unfiltered = _norm3(w)
        if self.phase != "tare":
            self.max_force = max(self.max_force, self.force)
        on, off = self.on, self.off
        decide = self.force
        if self.phase == "transit":
            # a collision on the way: the unfiltered force decides (with the debouncing), or the
            # low-pass lets a pushing contact grow for 30 ms before it is seen
            on, off = self.transit, self.transit * off / on
            decide = unfiltered
        active = self.phase not in ("tare", "idle")  # no contacts while standing still to tare
        raw = active and decide > (off if self.in_contact else on)
        was = self.in_contact
        # the limit acts on the unfiltered force: the low-pass would let an impact grow for ~30 ms
        peak = self.last_peak = max(self.force, unfiltered)
        if active and peak > cfg.force_limit:
            self.peak_force = max(self.peak_force, peak)
            self.overload = True
            self.in_contact, self._pending = True, 0.0
        elif raw != self.in_contact:
            self._pending += dt
            # 1 us of slack: 8 samples of a 1 kHz clock add up to 7.999999 ms or 8.000001 ms, and
            # the decision must not depend on how the stamps were rounded (on the wire: to 1 ns)
            if self._pending + 1e-6 >= (cfg.debounce_on if raw else cfg.debounce_off):
                self.in_contact, self._pending = raw, 0.0
        else:
            self._pending = 0.0
        # travel is the tip's displacement from where the phase began, or from the last event of
        # the slide: a path length would add up the encoder noise of every sample
        tip = p + R @ self.robot.tip_ee
        if self._last_tip is None:
            self._last_tip = tip
        travel = self._travel_base + _norm3(tip - self._last_tip)
        onset, loss = self.in_contact and not was, was and not self.in_contact
        q = np.asarray(s.q, dtype=np.float64)
        if self.phase == "transit" and onset:
            self.collided = True
            self._emit(q, 1)
        elif self.phase == "approach":
            if onset and not self.touched:
                self.touched = True
                self._emit(q, 1)
            elif not self.touched and travel >= self._next_event:
                self._approach.append((travel, q.copy()))
                self._next_event += 2.0 * self.spacing
        elif self.phase == "slide" and not self.lost:
            if loss:
                self.lost = True
                self._emit(q, 0)
            elif travel >= self._next_event:
                self._emit(q, int(self.in_contact))
                self._last_tip, self._travel_base = tip, self._next_event
                self._next_event += self.spacing
        return self.in_contact

    def _emit(self, q: np.ndarray, c: int) -> None:
        self._q.append(q.copy())
        self._c.append(c)

    def finish(self, outcome: Outcome) -> ContactEvents:
        """Z_t of the action. A miss (an approach without a touch) reports no contact over the
        last `miss_window` of the way down, where the surface was expected."""
        if not self.touched and not self.collided and self._approach:
            end = self._approach[-1][0]
            for travel, q in self._approach:
                if travel >= end - self.config.miss_window:
                    self._emit(q, 0)
        q = np.stack(self._q) if self._q else np.zeros((0, self.robot.nq))
        return ContactEvents(self.action, q, np.asarray(self._c, dtype=np.int32), outcome)


class ContactStream:
    """The contact service's handler: the driver's raw stream in, one ContactEvents per action
    out. Each sample says which action and phase it belongs to; the driver's end-of-action
    status says how many samples the action had, so that the events are only made once all of
    them are in (the stream and the status travel separately).

    `state(action, phase, event_spacing, sample)` feeds a sample; `done(action, outcome,
    samples)` marks the action's end. Both return the action's ContactEvents once it is
    complete, else None. `flush(action)` completes an action with what has arrived (samples
    lost on the way)."""

    def __init__(self, robot: RobotModel, config: ContactConfig):
        self.detector = ContactDetector(robot, config)
        self.action = -1
        self.received = 0
        self.finished = False  # the retract's samples after the detector finished are not fed
        self._done: tuple[Outcome, int] | None = None  # (outcome, expected samples)

    def state(self, action: int, phase: str, event_spacing: float, sample: RobotState) -> ContactEvents | None:
        if action != self.action:
            if action < self.action:
                return None  # a late sample of an action already out
            self._start(action, event_spacing)
        self.received += 1
        if not self.finished:
            if phase == "retract":
                self.finished = True
            else:
                if phase != self.detector.phase:
                    self.detector.set_phase(phase)
                self.detector.update(sample)
        return self._complete()

    def done(self, action: int, outcome: Outcome, samples: int) -> ContactEvents | None:
        if action != self.action:  # nothing of it arrived (refused, or every sample lost)
            if action < self.action:
                return None
            self._start(action, self.detector.spacing)
        self._done = (outcome, samples)
        return self._complete()

    def _start(self, action: int, event_spacing: float) -> None:
        self.detector.begin(action, event_spacing)
        self.action, self.received, self.finished, self._done = action, 0, False, None

    def pending(self) -> tuple[int, int, int] | None:
        """(action, samples received, samples expected) while an ended action waits for samples."""
        return None if self._done is None else (self.action, self.received, self._done[1])

    def flush(self, action: int) -> ContactEvents | None:
        if self._done is None or action != self.action:
            return None
        self.received = self._done[1]
        return self._complete()

    def _complete(self) -> ContactEvents | None:
        if self._done is None or self.received < self._done[1]:
            return None
        outcome, _ = self._done
        self._done, self.finished = None, True
        return self.detector.finish(outcome)
