"""The touch-and-slide skill of Section V-A, for any arm behind an `ArmBackend`: from home (or
from the start of the action before, `SlideCommand.hop_from`), the transit to the start along
the planner's waypoints (joint impedance), the approach along -n (Cartesian impedance) until the
contact detector sees a touch, the slide pressing with a constant force, the retract to the
start; there the arm waits for the next command (`mujoco.park_timeout`) or goes home. The force,
collision and time limits abort an action, and an aborted one always ends at home. The contact
detector runs on every raw sample, so the skill returns the action's ContactEvents as a contact
service would make them from the stream.

The backend is the arm: its state, one control period of tracking a joint or a Cartesian target,
its own collision reflex. A torque-controlled simulator closes the impedance law here in Python
(`TorqueImpedance`, one MuJoCo step a period); a real arm streams the targets to the impedance
controllers of its own realtime loop (franky's trackers on a Franka). Poses reach it in its
control frame (`to_control`): a simulator's world frame, a real arm's base frame; the skill only
moves along lines and normals in that frame."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from ..actions import (RAMP_TIME, approach_posture, command_route, command_start, ee_pose_for_tip, hop_joint_path,
                       joint_travel, path_corners, slow_split)
from ..config import ContactConfig, MujocoConfig
from ..contact import PHASES, ContactDetector
from ..robot import RobotModel
from ..types import TRANSIT_BACKOFF, ContactEvents, Outcome, OutcomeKind, RobotState, SlideCommand, quantize_state

__all__ = ["ActionLog", "ArmBackend", "ArmFault", "TorqueImpedance", "TouchSlideSkill"]

log = logging.getLogger(__name__)

_SETTLE_MAX = 1.0  # s a joint move may take to settle at its end
_PRESS_HOLD = 0.2  # s of pressing after the touch, before the slide starts
_MAX_DROP = 0.01  # m the hand may sink below the touch height while sliding before it stops
_CLEARANCE = 0.005  # m above the touch height the way back along a slide goes
# m off the slide's face (from _CLEARANCE) the lift after a slide goes at near_speed: the
# transit's slow stretch near the object (actions.slow_clearance, 5 cm) less _CLEARANCE
_LIFT_NEAR = 0.045
_STOP_HOLD = 0.1  # s the arm holds still after a collision before it backs out
_CRUSH = 2.0  # x contact.force_limit: a force this large on the way back halts the arm


class ArmBackend(Protocol):
    """One arm under impedance control at a fixed period. Positions and rotations are of the tip
    in the backend's control frame; joint quantities (nq,) in rad, rad/s, N m."""

    timestep: float  # s, one control period

    def q(self) -> np.ndarray: ...

    def dq(self) -> np.ndarray: ...

    def tip(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,) m, rotation matrix (3, 3)) of the tip."""

    def track_joints(self, q_target: np.ndarray) -> RobotState:
        """One period of joint impedance towards q_target (gains: `mujoco.joint_stiffness`); the
        measured sample after it."""

    def track_cartesian(self, p_tip: np.ndarray, R_tip: np.ndarray, q_posture: np.ndarray,
                        force: np.ndarray | None) -> RobotState:
        """One period of Cartesian impedance of the tip towards (p_tip, R_tip) with q_posture in
        the nullspace, plus a feed-forward force (3,) N at the tip; the sample after it."""

    def collision(self) -> str | None:
        """Why the arm's own collision reflex fires after the last period, or None."""

    def to_control(self, T_base_ee: np.ndarray, lead_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position of the hand point lead_ee, rotation) in the control frame for a hand pose
        (7,) in the base frame."""

    def rotate(self, v_base: np.ndarray) -> np.ndarray:
        """A base-frame direction (3,) in the control frame."""

    def begin_action(self) -> None:
        """Reset the per-action bookkeeping (a simulator's ground truth)."""

    def render(self, name: str) -> None:
        """Keep a picture of the arm now, where the backend can."""

    def close(self) -> None:
        """Release the arm (a connection, a controller)."""

    def halt(self) -> None:
        """Stop now and move no more, not even on close (a fault: something is being crushed)."""


class ArmFault(RuntimeError):
    """The skill stopped the arm where it is: a force far over the limit where nothing should
    push (the way back). Nothing moves it again automatically."""


class TorqueImpedance:
    """The impedance laws as joint torques, for a backend that is torque-controlled at the
    skill's period: Cartesian impedance of the tip with a nullspace posture, and joint
    impedance; `bias` (gravity, Coriolis) is the backend's, added to both. Gains from `config`."""

    def __init__(self, config: MujocoConfig, nq: int):
        Kt, Kr, z = config.stiffness_trans, config.stiffness_rot, config.damping_ratio
        self._K = np.array([Kt] * 3 + [Kr] * 3)
        # critical damping for ~2 kg at the hand and ~0.05 kg m^2 about it
        self._D = 2.0 * z * np.sqrt(self._K * np.array([2.0] * 3 + [0.05] * 3))
        self._kn, self._dn = config.nullspace_stiffness, 2.0 * np.sqrt(config.nullspace_stiffness)
        self._eps6 = 1e-4 * np.eye(6)
        kq = np.array(config.joint_stiffness, dtype=np.float64)
        if len(kq) != nq:
            raise ValueError(f"mujoco.joint_stiffness has {len(kq)} values, the arm has {nq} joints")
        self._Kq, self._Dq = kq, 2.0 * np.sqrt(kq * 0.3)  # ~0.3 kg m^2 reflected inertia per joint

    def cartesian(self, J: np.ndarray, q: np.ndarray, dq: np.ndarray, p: np.ndarray, R: np.ndarray,
                  p_tip: np.ndarray, R_tip: np.ndarray, q_posture: np.ndarray, force: np.ndarray | None,
                  bias: np.ndarray) -> np.ndarray:
        """Joint torques (nq,) for the tip at (p, R) with Jacobian J (6, nq), linear rows first."""
        # orientation error 0.5 sum_i r_i x rd_i = 0.5 vee(Rd R^T - R Rd^T) (np.cross is slow here)
        S = R_tip @ R.T
        e = np.empty(6)
        e[:3] = p_tip - p
        e[3:] = 0.5 * (S[[2, 0, 1], [1, 2, 0]] - S[[1, 2, 0], [2, 0, 1]])
        F = self._K * e - self._D * (J @ dq)
        if force is not None:
            F[:3] += force
        # the posture's torque v through the nullspace projector I - J^T (J J^T + eps)^-1 J
        # (damped pseudo-inverse), applied to v rather than formed: one solve of a vector
        v = self._kn * (q_posture - q) - self._dn * dq
        return J.T @ (F - np.linalg.solve(J @ J.T + self._eps6, J @ v)) + v + bias

    def joints(self, q: np.ndarray, dq: np.ndarray, q_target: np.ndarray, bias: np.ndarray) -> np.ndarray:
        return self._Kq * (q_target - q) - self._Dq * dq + bias


@dataclass
class ActionLog:
    """Robot time of one action (s)."""

    robot_time_s: float = 0.0


class _Abort(Exception):
    pass


def rest_to_rest(length: float, speed: float, dt: float, ramp: float = RAMP_TIME) -> np.ndarray:
    """(K,) m along a way of `length` m at each step dt (s) of a move from rest to rest that never
    goes faster than `speed` (m/s): a half-cosine ramp of `ramp` s up to it, `speed`, the same
    ramp down; a way too short to reach it ramps up and down at the same peak acceleration. The
    last is `length`. A speed is a bound, not an average: an impact's force goes with the speed
    it comes at (a cosine from rest to rest peaks at pi/2 times its average)."""
    if length <= 0.0:
        return np.zeros(max(1, int(np.ceil(0.05 / dt))))
    if length < speed * ramp:
        ramp = float(np.sqrt(length * ramp / speed))
    v = min(speed, length / ramp)
    total = length / v + ramp
    t = np.arange(1, int(np.ceil(total / dt)) + 1) * (total / np.ceil(total / dt))

    def up(t):  # m covered t s after rest, ramping
        return 0.5 * v * (t - ramp / np.pi * np.sin(np.pi * t / ramp))

    u = np.where(t < ramp, up(np.minimum(t, ramp)), 0.5 * v * ramp + v * (t - ramp))
    return np.where(t > total - ramp, length - up(np.clip(total - t, 0.0, ramp)), u)


def slide_schedule(length: float, slow: float, speed: float, slow_speed: float, dt: float) -> np.ndarray:
    """(K,) m along a slide of `length` m at each step dt (s): at `speed`, its last `slow` m at
    slow_speed (m/s). The last is `length`."""
    fast = length - slow
    n_fast, n_slow = int(np.ceil(fast / speed / dt)), int(np.ceil(slow / slow_speed / dt))
    return np.concatenate([np.arange(1, n_fast + 1) * (fast / max(n_fast, 1)),
                           fast + np.arange(1, n_slow + 1) * (slow / max(n_slow, 1))])


class TouchSlideSkill:
    """Executes SlideCommands (base frame) on an arm; `execute(cmd)` returns the action's
    ContactEvents as the contact detector made them from the raw stream. `on_sample(state,
    phase)`, when given, sees every raw sample (the driver service publishes it);
    `should_stop()`, when given and true, aborts the action under way (shutdown): the arm stops
    and goes home. The impedance gains, speeds and limits are `config`'s."""

    def __init__(self, arm: ArmBackend, robot: RobotModel, config: MujocoConfig, contact: ContactConfig,
                 on_sample: Callable[[RobotState, str], None] | None = None,
                 should_stop: Callable[[], bool] | None = None):
        self.arm, self.robot, self.config = arm, robot, config
        self.detector = ContactDetector(robot, contact)
        self.on_sample, self.should_stop = on_sample, should_stop
        self.last = ActionLog()
        self._retract_from = 0.0  # N, the force when the way back began
        self._passed = 0  # the last point of the joint path being tracked that the arm has passed
        # (action, its route from home (K, nq)) while the arm waits at that action's start
        self._parked: tuple[int, np.ndarray] | None = None
        self.robot_time_s, self.phase_time_s = 0.0, dict.fromkeys(PHASES, 0.0)
        self._hold(0.3, "tare")  # settle under the controller; the sensor's offset is tared
        self._hold(0.01, "idle")
        # the actions' robot time (s), in all and by phase, an action cut short by a fault included:
        # the settling above is not an action's
        self.robot_time_s, self.phase_time_s = 0.0, dict.fromkeys(PHASES, 0.0)

    # --- the controller -------------------------------------------------------------------
    def _step(self, p_tip: np.ndarray, R_tip: np.ndarray, q_posture: np.ndarray, phase: str,
              force: np.ndarray | None = None) -> bool:
        """One control period of Cartesian impedance towards (p_tip, R_tip), optional
        feed-forward force at the tip (control frame, N), posture in the nullspace; then the raw
        sample goes to the detector. Returns the detected contact state."""
        return self._advance(self.arm.track_cartesian(p_tip, R_tip, q_posture, force), phase)

    def _advance(self, state: RobotState, phase: str) -> bool:
        """The sample of one control period, at the stream's resolution, goes to the detector,
        whose contact state is returned; the force and time limits abort the action."""
        cfg = self.config
        state = quantize_state(state)  # what the contact service and replay see too, bit for bit
        self.last.robot_time_s += self.arm.timestep
        self.robot_time_s += self.arm.timestep
        self.phase_time_s[phase] += self.arm.timestep
        if self.on_sample is not None:
            self.on_sample(state, phase)
        contact = self.detector.update(state)
        # nothing but a crush stops the retract: moving away from a contact never makes it worse,
        # and the way back is finite and must end at home, where the next action starts from
        if phase == "retract":
            # over the force at which the way back began: a hit that ended the action decays there
            peak = self.detector.last_peak
            if peak > max(_CRUSH * self.detector.config.force_limit, self._retract_from):
                self.arm.halt()
                raise ArmFault(f"{peak:.0f} N on the way back (over {_CRUSH:g} x contact.force_limit): the arm is "
                               f"stopped where it is; check the cell before moving it")
        else:
            if self.detector.overload:
                raise _Abort(f"force limit ({self.detector.peak_force:.1f} N > {self.detector.config.force_limit:g} N)")
            reflex = self.arm.collision()
            if reflex is not None:
                raise _Abort(reflex)
            j = self._at_limit(state.q) if phase == "approach" else None
            if j is not None:
                raise _Abort(f"joint {j + 1} at its limit ({state.q[j]:.3f} rad)")
            if self.last.robot_time_s > cfg.max_action_time:
                raise _Abort(f"took longer than {cfg.max_action_time:g} s")
            if self.should_stop is not None and self.should_stop():
                raise _Abort("stopped: the driver is shutting down")
        return contact

    def _at_limit(self, q: np.ndarray) -> int | None:
        """The first joint within joint_limit_stop of its limit, or None."""
        stop = self.config.joint_limit_stop
        near = np.nonzero((q < self.robot.q_lower + stop) | (q > self.robot.q_upper - stop))[0]
        return int(near[0]) if len(near) else None

    def _step_joints(self, q_target: np.ndarray, phase: str) -> bool:
        """One control period of joint impedance (free-space moves)."""
        return self._advance(self.arm.track_joints(q_target), phase)

    def stats(self) -> dict:
        """Run statistics for result.json: the largest external force the detector measured
        (what the force limit acts on), the robot time of all actions, and by phase."""
        return {"max_contact_force_n": self.detector.max_force, "sim_time_s": self.robot_time_s,
                "robot_time_by_phase_s": dict(self.phase_time_s)}

    @property
    def parks(self) -> bool:
        """Whether the arm waits at an action's start after a touch or a miss (`go_home`)."""
        return self.config.park_timeout > 0

    def close(self) -> None:
        self.go_home()
        self.arm.close()

    def go_home(self) -> None:
        """An arm that waits at an action's start goes home the way it came (at transit speed:
        away from the object); at home, nothing moves."""
        if self._parked is not None:
            route = self._parked[1]
            self._parked = None
            self._back_home(route)

    def _back_home(self, route: np.ndarray, n: np.ndarray | None = None, above: float = 0.0) -> None:
        """From the start of `route` (a way from home), home along it reversed: its first
        TRANSIT_BACKOFF at near speed, for it begins next to the object (from a start under a
        table's top, at transit speed the lagging arm rose into it: 22 N, and 60 N on the retract
        along the same way), then at transit speed. With n and `above` (m): from a hand that far
        up its last stretch (which comes in along n): the route's postures nearer the start are
        left out."""
        back = route[::-1]
        if above > 0.0:
            start = self.robot.fk(back[0])[:3]
            height = np.array([float((self.robot.fk(q)[:3] - start) @ n) for q in back])
            high = np.nonzero(height >= above - 1e-3)[0]
            back = back[high[0] if len(high) else int(np.argmax(height)):]
        lead, rest = self._split_start(np.concatenate([self.arm.q()[None], back]), TRANSIT_BACKOFF)
        self._move_joints(lead, self.config.near_speed, "retract", False)
        self._move_joints(rest, self.config.transit_speed, "retract", False)

    def _way_in(self, cmd: SlideCommand, route: np.ndarray) -> tuple[np.ndarray, float, np.ndarray | None]:
        """(joint path from where the arm is to the start, its slow distance, the route from
        home to where the arm waits (the way home from the path's first point, reversed) or None
        at home). From home: the command's route. Waiting at the start of action cmd.hop_from:
        the hop; waiting elsewhere, or where the arm cannot follow the hop: home first, along the
        way it came, then the route."""
        if self._parked is None:
            return route, cmd.slow_distance, None
        parked, before = self._parked
        q_now = self.arm.q().copy()
        home = np.concatenate([q_now[None], before[::-1]])
        if cmd.hop_from == parked:
            hop = hop_joint_path(self.robot, q_now, cmd.hop_via_base, command_start(cmd, self.robot.tip_ee), route[-1])
            if hop is not None:
                return hop, cmd.hop_slow_distance, before
            log.info("action %d: the arm cannot follow the hop from action %d: home first", cmd.action, parked)
        return np.concatenate([home, route[1:]]), cmd.slow_distance, before

    # --- motions ----------------------------------------------------------------------------
    def _tip(self) -> np.ndarray:
        return self.arm.tip()[0].copy()

    def _hold(self, duration: float, phase: str) -> None:
        """Stay where the hand is (joint impedance at the current angles)."""
        self.detector.set_phase(phase)
        q = self.arm.q().copy()
        for _ in range(int(round(duration / self.arm.timestep))):
            self._step_joints(q, phase)

    def _split(self, path: np.ndarray, slow_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(fast part, slow part) of a joint path, split at `slow_split`."""
        k = slow_split(self.robot, path, slow_distance)
        return path[:k + 1], path[k:]

    def _split_start(self, path: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(the first `distance` m of a joint path's hand travel, the rest), sharing a point."""
        if len(path) < 2:
            return path, path[-1:]
        rest, lead = self._split(path[::-1], distance)
        return lead[::-1], rest[::-1]

    def _move_joints(self, path: np.ndarray, speed: float, phase: str, stop_on_contact: bool) -> int | None:
        """Track a joint path (joint impedance), timed so that no point of the arm or the hand
        moves faster than `speed` (`joint_travel`, `rest_to_rest`), coming to rest at each
        corner (`path_corners`: the way home and out again turns back there; at speed, the
        Kinova's wrist reversing read 8 N at its sensor, a touch 45 cm from the table); then
        settle. Returns None, or the last path point it passed when it stopped on
        a contact: then it holds the measured pose, so that the target does not keep pushing into
        the object."""
        if len(path) < 2:  # nothing to move along (all of a transit slow, or all fast)
            return None
        ends = [0, *path_corners(path), len(path) - 1]
        for a, b in zip(ends[:-1], ends[1:]):
            stopped = self._move_joints_smoothly(path[a:b + 1], speed, phase, stop_on_contact, a)
            if stopped is not None:
                return stopped
        return None

    def _move_joints_smoothly(self, path: np.ndarray, speed: float, phase: str, stop_on_contact: bool,
                              first: int) -> int | None:
        """_move_joints along a path without corners from rest to rest; `first`: the index of its
        first point in the path _move_joints was given, which its indices count in."""
        knots = np.concatenate([[0.0], np.cumsum(joint_travel(self.robot, path))])  # m along it
        self.detector.set_phase(phase)
        # every period's target at once: the segment each falls on, and how far along it
        u = rest_to_rest(float(knots[-1]), speed, self.arm.timestep)
        seg = np.minimum(np.searchsorted(knots, u, side="right") - 1, len(path) - 2)
        span = knots[seg + 1] - knots[seg]
        f = np.where(span > 0.0, np.minimum(1.0, (u - knots[seg]) / np.where(span > 0.0, span, 1.0)), 0.0)[:, None]
        targets = (1 - f) * path[seg] + f * path[seg + 1]
        for i, q_target in zip(seg.tolist(), targets):
            self._passed = first + i
            if self._step_joints(q_target, phase) and stop_on_contact:
                self._stop(phase)
                return first + i
        for _ in range(int(_SETTLE_MAX / self.arm.timestep)):
            if np.max(np.abs(self.arm.q() - path[-1])) < 1e-3 and np.max(np.abs(self.arm.dq())) < 0.01:
                break
            if self._step_joints(path[-1], phase) and stop_on_contact:
                self._stop(phase)
                return first + len(path) - 1
        return None

    def _stop(self, phase: str) -> None:
        """After a collision: hold where the arm is now, not where its target was."""
        q = self.arm.q().copy()
        for _ in range(int(_STOP_HOLD / self.arm.timestep)):
            self._step_joints(q, phase)

    def _move_cartesian(self, T_from: np.ndarray, T_to: np.ndarray, q_posture: np.ndarray, speed: float,
                        phase: str, stop_on_contact: bool, guard: float | None = None, smooth: bool = False) -> bool:
        """Tip target along the straight line between two base-frame hand poses of the same
        orientation (Cartesian impedance), at a constant speed, or with `smooth` from rest to rest
        (`rest_to_rest`). Returns True if it stopped on a contact, or where the (low-pass
        filtered) force exceeded `guard` (N)."""
        tip = self.robot.tip_ee
        (p0, R), (p1, _) = self.arm.to_control(T_from, tip), self.arm.to_control(T_to, tip)
        length = float(np.linalg.norm(p1 - p0))
        if smooth:
            along = rest_to_rest(length, speed, self.arm.timestep) / max(length, 1e-12)
        else:
            steps = int(np.ceil(max(length / speed, 0.05) / self.arm.timestep))
            along = np.arange(1, steps + 1) / steps
        self.detector.set_phase(phase)
        for s in along:
            contact = self._step((1 - s) * p0 + s * p1, R, q_posture, phase)
            if (contact and stop_on_contact) or (guard is not None and self.detector.force > guard):
                return True
        return False

    def _render(self, tag: str) -> None:
        self.arm.render(f"action{self.detector.action:03d}-{tag}")

    # --- one action --------------------------------------------------------------------------
    def execute(self, cmd: SlideCommand) -> ContactEvents:
        """From home, or the start of an earlier action where the arm waits (`_way_in`): transit
        to the start (joint space, along the planner's waypoints), tare, approach along -n under
        Cartesian impedance until the detector sees contact, slide, retract to the start and wait
        there (mujoco.park_timeout) or go home. Commands the arm cannot follow are refused
        before it moves."""
        cfg, robot, det = self.config, self.robot, self.detector
        self.last = ActionLog()
        self._T_touch = None  # the hand's pose where the slide began (base frame)
        self.arm.begin_action()
        try:
            cmd.check(robot.nq)
        except ValueError as exc:
            det.begin(cmd.action, 0.01)
            return det.finish(Outcome.refused(f"bad command: {exc}"))
        n, d = np.asarray(cmd.n_base, dtype=np.float64), np.asarray(cmd.slide_base, dtype=np.float64)
        lead = robot.tip_ee if cmd.lead_ee is None else cmd.lead_ee
        pose = lambda p: ee_pose_for_tip(p, cmd.quat_base_ee, lead)  # noqa: E731
        det.begin(cmd.action, cmd.event_spacing)
        r = np.asarray(cmd.r_base, dtype=np.float64)
        T_start, T_far = command_start(cmd, robot.tip_ee), pose(r - cmd.overshoot * n)
        transit = command_route(robot, cmd)
        if transit is None:
            return det.finish(Outcome.refused("start pose unreachable"))
        q_contact = approach_posture(lambda T, seed: robot.ik(T, seed, restarts=0), T_start, pose(r), transit[-1])
        if q_contact is None:
            return det.finish(Outcome.refused("contact pose unreachable along the approach"))
        way_in, slow, way_out = self._way_in(cmd, transit)
        hit = robot.self_violation(np.concatenate([way_in, q_contact[None]]))
        if hit is not None:
            hand, link, gap = hit[1]
            return det.finish(Outcome.refused(f"the arm would hit itself: {hand} {100 * gap:.1f} cm from {link}"))
        self._parked = None  # (from here on the arm leaves where it waited)
        far, near = self._split(way_in, slow)
        legs = [(far, cfg.transit_speed), (near, cfg.near_speed)]
        if way_out is not None:  # from a start, next to the object: away from it slowly first (`_back_home`)
            lead, far = self._split_start(far, TRANSIT_BACKOFF)
            legs = [(lead, cfg.near_speed), (far, cfg.transit_speed), (near, cfg.near_speed)]
        outcome, way_back, interrupted = Outcome.touched(), None, False
        try:
            self._hold(det.config.tare_time + 0.05, "tare")
            for i, (leg, speed) in enumerate(legs):
                reason = "contact on the way to the start"
                try:
                    stopped = self._move_joints(leg, speed, "transit", True)
                except _Abort as exc:  # the force limit or the arm's collision reflex
                    stopped, reason = self._passed, f"{exc} on the way to the start"
                except KeyboardInterrupt:  # SIGINT/SIGTERM in a process that drives the arm itself
                    stopped, reason, interrupted = self._passed, "interrupted on the way to the start", True
                if stopped is not None:
                    # back out the way it came, which was free, from the path point nearest to where
                    # the arm is: it lags its target, and the points it has not reached are in the object
                    passed = np.concatenate([done for done, _ in legs[:i]] + [leg[: stopped + 1]])
                    q_now = self.arm.q().copy()
                    j = int(np.argmin(np.linalg.norm(passed - q_now, axis=1)))
                    way_back = np.concatenate([q_now[None], passed[:max(j, 1)][::-1]])
                    raise _Abort(reason)
            self._hold(det.config.tare_time + 0.05, "tare")
            touched = self._move_cartesian(T_start, T_far, q_contact, cfg.approach_speed, "approach", True)
            self._render("touch" if touched else "miss")
            if touched:
                self._slide(cmd, n, d, q_contact)
                self._render("slide")
            else:
                outcome = Outcome.missed()
        except _Abort as exc:
            outcome = Outcome.aborted(str(exc))
        except KeyboardInterrupt:
            outcome, interrupted = Outcome.aborted("interrupted"), True
        events = det.finish(outcome)
        # an interrupted action still ends with the arm off the object and home: then the interrupt goes on
        # after a touch or a miss the arm may wait at the start, for a next action that goes on from there
        park = not interrupted and outcome.kind in (OutcomeKind.TOUCHED, OutcomeKind.MISSED) and self.parks
        self._retract(n, T_start, transit, way_back, cmd.action if park else None, way_out)
        log.info("action %d: %s, %d events, %.1f s of robot time", cmd.action, outcome, events.count,
                 self.last.robot_time_s)
        if interrupted:
            raise KeyboardInterrupt
        return events

    def _slide(self, cmd: SlideCommand, n: np.ndarray, d: np.ndarray, q_posture: np.ndarray) -> None:
        """Press along -n with press_force (as measured) while the tangential target moves along d; stop
        when the detector loses contact, the hand sinks past the touch height, the hand is pushed
        against something (slide_stop_force), a joint comes near its limit, or at max_slide."""
        cfg = self.config
        n_c, d_c = self.arm.rotate(n), self.arm.rotate(d)
        p_touch = self._tip()
        self._T_touch = self.robot.fk(self.arm.q().copy())
        R = self.arm.tip()[1].copy()
        press = cfg.press_force  # N along -n, commanded
        self.detector.set_phase("slide")

        def step(s: float) -> None:
            nonlocal press
            # along n the target follows the tip, so that the impedance adds nothing there and
            # the pressing force is the feed-forward alone
            p = p_touch + s * d_c + ((self._tip() - p_touch) @ n_c) * n_c
            self._step(p, R, q_posture, "slide", -press * n_c)
            # a slow integral on the measured force holds it at press_force: a spring's feed-forward
            # (the Franka's impedance) is off by its stiffness times the two kinematic models'
            # disagreement, and a press the detector reads under its off threshold ends the slide
            press += cfg.press_gain * (cfg.press_force - self.detector.force) * self.arm.timestep
            press = min(max(press, 0.5 * cfg.press_force), 2.0 * cfg.press_force)

        for _ in range(int(_PRESS_HOLD / self.arm.timestep)):
            step(0.0)
        for s in slide_schedule(cmd.max_slide, cmd.slow_slide, cfg.slide_speed, cfg.slide_near_speed,
                                self.arm.timestep):
            step(s)
            why = ("contact lost" if self.detector.lost else
                   "the hand sank past the touch" if (self._tip() - p_touch) @ n_c < -_MAX_DROP else
                   "pushed against something" if self.detector.force > cfg.slide_stop_force else
                   f"joint {limit} near its limit" if (limit := self._at_limit(self.arm.q())) is not None else None)
            if why is not None:
                log.debug("action %d: the slide ended after %.3f m: %s", cmd.action, s, why)
                return

    def _retract(self, n: np.ndarray, T_start: np.ndarray, way_in: np.ndarray, way_back: np.ndarray | None,
                 park: int | None = None, waited_on: np.ndarray | None = None) -> None:
        """Back the way the hand came, which was free: after a collision on the way in, along
        `way_back` (slowly: it starts at the object), and from the start where the arm waited
        home along the route to it, `waited_on` (`_back_home`); after a slide, off the surface by
        _CLEARANCE over the touch height (stopping short where the force grows: the hand may have
        slid under something) and back along the slide to above the touch point; then along n
        to the start's distance from the surface, across to the start (where the force grows on
        the way, home from there), and the way from home (`way_in`) reversed; or, with `park` (the
        action), it waits at the start (`go_home`). Contacts, the force limits and the action's
        time limit do not stop it: it moves away from the object."""
        robot, cfg = self.robot, self.config
        self._retract_from = max(self.detector.last_peak, self.detector.peak_force)
        # the action's events are out: the way home starts from a fresh detector state
        self.detector.begin(self.detector.action, self.detector.spacing)
        if way_back is not None:  # slowly off the object, then at transit speed
            home_side, near_side = self._split(way_back[::-1], TRANSIT_BACKOFF)
            self._move_joints(near_side[::-1], cfg.near_speed, "retract", False)
            self._move_joints(home_side[::-1], cfg.transit_speed, "retract", False)
            if waited_on is not None:
                self._back_home(waited_on)
            return
        q_now = self.arm.q().copy()
        T_now = robot.fk(q_now)
        if self._T_touch is not None:
            # lifting where a slide ended can push into what the hand slid under (a table's top,
            # from below); the way the slide came is free
            p_touch = self._T_touch[:3]
            rise = max(0.0, float((p_touch - T_now[:3]) @ n)) + _CLEARANCE
            T_off = np.concatenate([T_now[:3] + rise * n, T_now[3:]])
            self._move_cartesian(T_now, T_off, q_now, cfg.near_speed, "retract", False,
                                 guard=max(cfg.slide_stop_force, self._retract_from))
            T_now = robot.fk(self.arm.q().copy())
            T_back = np.concatenate([p_touch + float((T_now[:3] - p_touch) @ n) * n, T_now[3:]])
            self._move_cartesian(T_now, T_back, q_now, 0.05, "retract", False)
            T_now = T_back
        lift = max(0.05, float((T_start[:3] - T_now[:3]) @ n))
        T_up = np.concatenate([T_now[:3] + lift * n, T_now[3:]])
        # back up the line the approach came down, which was free: from where the approach ended,
        # slowly; after a slide, off the surface already (by _CLEARANCE), at near_speed to
        # _LIFT_NEAR off it, then at transit speed: the line was free of the hand's lead, not of
        # its other parts, and the rest of the cell is as near it as a transit's slow stretch
        # (lifting off a table's apron at 0.22 m/s, the UR5's tool0 met the top's overhang at
        # 23.1 N true)
        if self._T_touch is None:
            self._move_cartesian(T_now, T_up, q_now, 0.05, "retract", False)
        else:
            T_near = np.concatenate([T_now[:3] + _LIFT_NEAR * n, T_now[3:]])  # (lift >= 5 cm: below T_up)
            self._move_cartesian(T_now, T_near, q_now, cfg.near_speed, "retract", False, smooth=True)
            self._move_cartesian(T_near, T_up, q_now, cfg.transit_speed, "retract", False, smooth=True)
        # across to the start, down towards the face where the approach touched within `lift` of
        # it: where the force grows on the way (the start lay at the face, and the hand, turned a
        # little by the press, met a board beside it: 38 N true on a shelf, and then it waited
        # there pressing), it stops, and goes home from there up the way in's last stretch, which
        # came in along n; no wait at a start it cannot reach
        if self._move_cartesian(T_up, T_start, way_in[-1], 0.05, "retract", False,
                                guard=max(cfg.slide_stop_force, self._retract_from)):
            height = float((robot.fk(self.arm.q().copy())[:3] - T_start[:3]) @ n)
            log.warning("action %d: the way back to the start met something %.1f cm short of it; home from there",
                        self.detector.action, 100 * height)
            self._back_home(way_in, n, height)
            return
        if park is None:
            self._back_home(way_in)
        else:
            self._parked = (park, way_in)
