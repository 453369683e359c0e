"""The Franka driver: the shared touch-and-slide skill (`skill.TouchSlideSkill`) on a real Franka
FR3 or Panda through franky (libfranka; franky-control on PyPI, used as an installed library).

The skill streams its targets every `franka.period` to franky's impedance trackers, whose 1 kHz
loops run in C++ on the robot's realtime connection: joint impedance for the free-space moves,
Cartesian impedance (with the planned posture in the nullspace) for the approach, the slide and
the retract. The arm has no wrist sensor: contact comes from the measured joint torques through
the robot's own external-torque estimate (`contact.source = "external_torque"`, the default) or
the momentum observer of `"joint_torque"`. The hand's kinematics are robot.urdf's
(the estimator's); at start-up they must agree with the robot's own end-effector pose to
`franka.model_tolerance`, or the wrong model is in use and the driver refuses to move.

Safety: the driver refuses to start when the robot is in a reflex, stopped by its user stop or
in another error, or cannot be reached; it sets the robot's own collision reflex thresholds
above the driver's force limit; it refuses skill speeds over `franka.max_speed`; a robot reflex
during an action ends the run (it is not recovered automatically: only a stop the driver causes
itself ends an action and goes on); `close` stops the controller and brings the arm back to the
pose it started in."""

from __future__ import annotations

import ipaddress
import logging
import time

import numpy as np

from .. import se3
from ..config import TORQUE_SOURCES, CalibrationConfig, FrankaConfig
from ..robot import RobotModel
from ..types import ContactEvents, Outcome, RobotState, SlideCommand
from .skill import TouchSlideSkill

__all__ = ["FrankaArm", "FrankaDryRun", "FrankaError", "FrankaTouchDriver", "check_config", "make"]

log = logging.getLogger(__name__)

# s of wall time without the robot's clock moving on: the connection (or the simulator) is gone
_CLOCK_TIMEOUT = 2.0
_BAD_MODES = ("Reflex", "UserStopped", "AutomaticErrorRecovery", "Guiding", "Other")


class FrankaError(ValueError):
    """The Franka cannot or must not be used now; the message says why and what to do (a
    ValueError: the command line prints it as one line and exits 2, as for any refused input)."""


def _errors(robot) -> str:
    """The names of the robot's active errors ('' when none)."""
    try:
        errs = robot.state.current_errors
        names = [n for n in dir(errs) if not n.startswith("_") and isinstance(getattr(errs, n), bool)
                 and getattr(errs, n)]
    except Exception:  # an error object franky cannot decode says nothing more
        return ""
    return ", ".join(names)


def _T_from_affine(a) -> np.ndarray:
    """(7,) pose from a franky Affine."""
    return np.concatenate([np.asarray(a.translation, dtype=np.float64), np.asarray(a.quaternion, dtype=np.float64)])


class FrankaArm:
    """A Franka as an `ArmBackend`; its control frame is the robot's base frame. Raises
    FrankaError when it cannot or must not move."""

    def __init__(self, robot_ip: str, robot: RobotModel, config: FrankaConfig, joint_stiffness, stiffness_trans: float,
                 stiffness_rot: float, nullspace_stiffness: float, contact_source: str = "external_torque"):
        try:
            import franky
        except ImportError:
            raise FrankaError("the Franka driver needs franky: pip install 'selfcal[franka]' (README, "
                              "\"Calibrating a real Franka\")") from None
        self._franky, self.robot, self.config = franky, robot, config
        self._external = contact_source == "external_torque"
        self.timestep = config.period
        self._Kq = np.asarray(joint_stiffness, dtype=np.float64)
        self._Kt, self._Kr, self._kn = stiffness_trans, stiffness_rot, nullspace_stiffness
        realtime = config.realtime
        if realtime == "auto":
            try:
                realtime = "ignore" if ipaddress.ip_address(robot_ip).is_loopback else "enforce"
            except ValueError:
                realtime = "enforce"
        rt = franky.RealtimeConfig.Ignore if realtime == "ignore" else franky.RealtimeConfig.Enforce
        try:
            self.arm = franky.Robot(robot_ip, realtime_config=rt)
        except franky.RealtimeException as exc:
            raise FrankaError(f"{exc}: libfranka needs a PREEMPT_RT kernel on this machine (README, \"Calibrating a "
                              f"real Franka\"); franka.realtime=ignore only for a simulator") from None
        except Exception as exc:
            raise FrankaError(f"cannot reach the Franka's FCI at {robot_ip}: {exc}. Is the robot on, its brakes open, "
                              f"FCI activated in Desk, and this machine wired to the control box's LAN port?") from None
        state = self.arm.state
        mode = state.robot_mode.name
        if mode in _BAD_MODES or self.arm.has_errors:
            errs = _errors(self.arm)
            raise FrankaError(f"the Franka at {robot_ip} is in mode {mode}" + (f" with errors: {errs}" if errs else "")
                              + ". Clear it (release the user stop, unlock in Desk, or recover with the pilot) and "
                                "start again: the driver does not move a robot in an error state")
        self.arm.relative_dynamics_factor = config.dynamics_factor
        self.arm.set_collision_behavior(list(config.collision_torques), list(config.collision_forces))
        self.q_start = np.asarray(state.q, dtype=np.float64).copy()  # where close() brings the arm back
        self._T_ee_flange = self._model_offset(state)
        self._tracker = None
        self._posture = None
        self._state = state
        self._reflex: str | None = None
        self._halted = False

    # --- kinematics ---------------------------------------------------------------------
    def _model_offset(self, state) -> np.ndarray:
        """(7,) the robot's end-effector frame in robot.urdf's ee frame, from one sample; FrankaError
        when the two disagree (a Panda model on an FR3, a wrong URDF)."""
        # the commanded pair, q_d and O_T_EE_d: both the robot's own kinematics of the same angles
        # (franky-sim reports O_T_EE of q_d too, so the measured pair would not match there)
        T_base_ee = self.robot.fk(np.asarray(state.q_d, dtype=np.float64))
        T_base_EE = _T_from_affine(state.O_T_EE_d)
        offset = se3.compose(se3.inverse(T_base_ee), T_base_EE)
        # the robot's EE is its flange plus F_T_EE: a rigid offset from ours, small where the models agree
        if float(np.linalg.norm(offset[:3])) > 0.3:
            raise FrankaError(f"the robot's end effector is {np.linalg.norm(offset[:3]):.3f} m from robot.urdf's "
                              f"{self.robot.config.ee_frame!r}: the kinematic model is not this robot's (--robot fr3 "
                              f"or panda?)")
        return offset

    def check_model(self) -> None:
        """At a second posture the offset must be the same: else the models differ."""
        state = self.arm.state
        offset = self._model_offset(state)
        gap = float(np.linalg.norm(offset[:3] - self._T_ee_flange[:3]))
        if gap > self.config.model_tolerance:
            raise FrankaError(f"robot.urdf's kinematics disagree with the robot's by {gap * 1e3:.1f} mm between two "
                              f"postures (franka.model_tolerance {self.config.model_tolerance * 1e3:.1f} mm): the wrong "
                              f"robot model (--robot fr3 or panda?)")

    def q(self) -> np.ndarray:
        return np.asarray(self._state.q, dtype=np.float64)

    def dq(self) -> np.ndarray:
        return np.asarray(self._state.dq, dtype=np.float64)

    def tip(self) -> tuple[np.ndarray, np.ndarray]:
        R, p = self.robot.fk_rotation_translation(self.q())
        return p + R @ self.robot.tip_ee, R

    def to_control(self, T_base_ee: np.ndarray, lead_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = se3.as_matrix(T_base_ee)[:3, :3]
        return np.asarray(T_base_ee[:3]) + R @ lead_ee, R

    def rotate(self, v_base: np.ndarray) -> np.ndarray:
        return np.asarray(v_base, dtype=np.float64)

    # --- control ------------------------------------------------------------------------
    def _sample(self) -> RobotState:
        s = self._state = self.arm.state
        if self._reflex is None and (not self.arm.is_in_control or s.robot_mode.name == "Reflex"):
            errs = _errors(self.arm)
            self._reflex = "the robot's collision reflex stopped it" + (f" ({errs})" if errs else "")
        # no wrist sensor: zeros; the contact detector uses the joint torques, measured (tau_J,
        # contact.source joint_torque) or the robot's own external-torque estimate (external_torque)
        tau = s.tau_ext_hat_filtered if self._external else s.tau_J
        return RobotState(float(s.time.to_sec()), np.asarray(s.q, dtype=np.float64),
                          np.asarray(s.dq, dtype=np.float64), np.asarray(tau, dtype=np.float64), np.zeros(6))

    def _period(self, tracker) -> RobotState:
        """Tick until the robot's own clock has moved on by one period, then sample. The skill's
        targets advance one period a step: paced by the host's clock alone, a host that falls
        behind, or a simulator slower than real time, would see its targets run ahead of the arm."""
        t_last = float(self._state.time.to_sec())
        deadline = time.monotonic() + _CLOCK_TIMEOUT
        while tracker.tick() is not None:  # None: no longer in control (_sample finds out why)
            if float(self.arm.state.time.to_sec()) - t_last >= 0.9 * self.timestep:
                break
            if time.monotonic() > deadline:
                raise FrankaError(f"the robot's clock stood still for {_CLOCK_TIMEOUT:g} s: the connection is lost")
        return self._sample()

    def _use(self, kind: str, q_posture: np.ndarray | None = None):
        franky = self._franky
        if self._reflex is not None:
            raise FrankaError(self._reflex)
        if self._tracker is not None and self._tracker[0] == kind and (
                kind == "joint" or np.array_equal(q_posture, self._posture)):
            return self._tracker[1]
        if kind == "joint":
            tracker = franky.JointImpedanceTracker(self.arm, stiffness=self._Kq, period=self.timestep)
        else:
            task = franky.PostureTask(np.asarray(q_posture, dtype=np.float64), float(self._kn))
            tracker = franky.CartesianImpedanceTracker(self.arm, translational_stiffness=self._Kt,
                                                       rotational_stiffness=self._Kr, posture_task=task,
                                                       period=self.timestep)
            self._posture = np.array(q_posture, dtype=np.float64)
        self._tracker = (kind, tracker)
        tracker.tick()
        return tracker

    def track_joints(self, q_target: np.ndarray) -> RobotState:
        tracker = self._use("joint")
        tracker.set_target(np.asarray(q_target, dtype=np.float64))
        return self._period(tracker)

    def track_cartesian(self, p_tip, R_tip, q_posture, force) -> RobotState:
        tracker = self._use("cartesian", q_posture)
        if force is not None:  # a spring's feed-forward: the target that far beyond the tip
            p_tip = p_tip + np.asarray(force) / self._Kt
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R_tip, p_tip - R_tip @ self.robot.tip_ee
        T_base_ee = se3.from_matrix(M)
        T_base_EE = se3.compose(T_base_ee, self._T_ee_flange)
        tracker.set_target(self._franky.Affine(T_base_EE[:3], T_base_EE[3:]))
        return self._period(tracker)

    def collision(self) -> str | None:
        if self._reflex is not None:
            raise FrankaError(f"{self._reflex}: the run stops; check the cell, recover the robot, start again")
        return None

    def begin_action(self) -> None:
        pass

    def render(self, name: str) -> None:
        pass

    def stop(self) -> None:
        """End the streaming controller; the arm brakes to rest (franky's TorqueStopMotion)."""
        if self._tracker is not None:
            try:
                self._tracker[1].stop()
            except Exception as exc:  # it may have faulted already: the stop is what matters
                log.warning("stopping the Franka's controller: %s", exc)
            self._tracker = None

    def move_to(self, q: np.ndarray) -> None:
        """A joint move at franka.dynamics_factor (franky's motion generator), to rest."""
        self.stop()
        if self._reflex is None and not self.arm.has_errors:
            self.arm.move(self._franky.JointMotion(np.asarray(q, dtype=np.float64).tolist()))
        self._state = self.arm.state

    def halt(self) -> None:
        """Stop and stay: close() will not move the arm either."""
        self._halted = True
        self.stop()

    def close(self) -> None:
        """Stop, then back to the pose the driver started in (unless halted by a fault)."""
        self.stop()
        if self._halted:
            log.error("the Franka was halted by a fault: it stays where it is")
            return
        try:
            self.move_to(self.q_start)
        except Exception as exc:
            log.error("the Franka did not return to its start pose: %s", exc)


class FrankaTouchDriver(TouchSlideSkill):
    """The touch-and-slide skill on a Franka: first a joint move to robot.q_home (the actions'
    home) and the check of the kinematic model there."""

    def __init__(self, arm: FrankaArm, robot: RobotModel, config: CalibrationConfig, on_sample=None, should_stop=None):
        arm.move_to(robot.q_neutral)
        arm.check_model()
        super().__init__(arm, robot, config.mujoco, config.contact, on_sample, should_stop)


def check_config(config: CalibrationConfig) -> None:
    """What must hold before the driver connects: FrankaError says what does not."""
    m, fc = config.mujoco, config.franka
    fast = {n: getattr(m, n) for n in ("transit_speed", "near_speed", "approach_speed", "slide_speed")
            if getattr(m, n) > fc.max_speed}
    if fast:
        raise FrankaError(f"skill speeds over franka.max_speed ({fc.max_speed} m/s): "
                          + ", ".join(f"mujoco.{k} = {v}" for k, v in fast.items()))
    if config.contact.source not in TORQUE_SOURCES:
        raise FrankaError(f"contact.source = {config.contact.source!r}: a Franka has no wrist sensor; use "
                          f"{' or '.join(TORQUE_SOURCES)}")


class FrankaDryRun:
    """--dry-run: the arm is connected and checked, every action refused before it moves, so that
    the plan can be looked at (the progress line, Rerun) with the robot standing still."""

    def __init__(self, arm: FrankaArm):
        self.arm = arm

    def execute(self, cmd: SlideCommand) -> ContactEvents:
        where = (f"touch at {np.round(cmd.r_base, 3).tolist()} m along {np.round(cmd.n_base, 2).tolist()}, slide "
                 f"{np.round(cmd.slide_base, 2).tolist()} (base frame)")
        log.info("dry run: action %d: %s", cmd.action, where)
        return ContactEvents(cmd.action, np.zeros((0, self.arm.robot.nq)), np.zeros(0, dtype=np.int32),
                             Outcome.refused(f"dry run, not executed: {where}"))

    def stats(self) -> dict:
        return {}

    def close(self) -> None:
        """Nothing moved: nothing to bring back."""

    def go_home(self) -> None:
        """Nothing moved."""


def make(ctx) -> FrankaTouchDriver | FrankaDryRun:
    """The registry's factory (`drivers.DRIVERS`): ctx.robot_ip is the robot's FCI address."""
    c = ctx.config
    if not ctx.robot_ip:
        raise FrankaError("the Franka driver needs the robot's address: --robot-ip IP")
    check_config(c)
    arm = FrankaArm(ctx.robot_ip, ctx.robot, c.franka, c.mujoco.joint_stiffness, c.mujoco.stiffness_trans,
                    c.mujoco.stiffness_rot, c.mujoco.nullspace_stiffness, c.contact.source)
    if ctx.dry_run:
        return FrankaDryRun(arm)
    try:
        return FrankaTouchDriver(arm, ctx.robot, c, on_sample=ctx.on_sample, should_stop=ctx.should_stop)
    except BaseException:
        arm.close()
        raise
