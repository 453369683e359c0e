"""The MuJoCo physics driver: the Panda (the URDF the estimator's kinematics use) at the hidden
true base pose beside the environment, torque controlled by a Cartesian impedance law, touching
and sliding as Section V-A describes. It reports only what a real arm would -- the raw stream of
encoders, joint torques and the wrist force/torque sensor, with noise -- and the contact detector
turns that stream into the action's Z_t. The truth stays inside this module.

Scene choices (measured with MuJoCo 4.0.1):
- The URDF is loaded with `fusestatic` off, or the hand is fused into link 7 and cannot carry
  the sensor; the fingers are welded closed (the estimator's hand model has them closed); the
  mimic equality is dropped; torque motors with the URDF's effort limits are added, and joint
  damping and armature set to realistic values (the URDF's 0.003 damping is not).
- The robot collides with the environment only, plus the hand with the upper arm (self-
  collision): hand/link7 contacts are not filtered by MuJoCo's parent rule and would load the
  sensor. The environment collides through exact convex parts (or a CoACD decomposition of a
  user mesh): MuJoCo would otherwise take a mesh's convex hull, and the table would have no
  space under it.
- 1 ms steps, implicitfast integration, elliptic friction cones. Sliding with the default
  contact stiffness chatters at ~90 Hz; friction 0.3, a softer solref (`mujoco.solref_timeconst`
  0.04 s: normal-force std 0.56 N while sliding, 6.3 N at 0.02 s) and the detector's 30 ms
  low-pass keep the measured normal force steady.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from dataclasses import dataclass

import numpy as np

from . import se3
from .actions import TRANSIT_BACKOFF, SlideCommand, ee_pose_for_tip, transit_joint_path, transit_waypoints
from .config import ContactConfig, MujocoConfig, SdfConfig
from .contact import ContactDetector, RobotState
from .environment import Environment, collision_parts
from .kinematic_sim import ContactEvents
from .robot import RobotModel

__all__ = ["ActionLog", "MujocoTouchDriver", "build_scene"]

log = logging.getLogger(__name__)

_ENV_BIT, _ARM_BIT, _HAND_BIT = 1, 2, 4
_SETTLE_MAX = 1.0  # s a joint move may take to settle at its end
_PRESS_HOLD = 0.2  # s of pressing after the touch, before the slide starts
_MAX_DROP = 0.01  # m the hand may sink below the touch height while sliding before it stops
_STOP_HOLD = 0.1  # s the arm holds still after a collision before it backs out


def _wxyz(q_xyzw):
    """MuJoCo quaternions are w first."""
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], dtype=np.float64)


def build_scene(robot: RobotModel, env: Environment, T_world_base: np.ndarray, config: MujocoConfig,
                sdf_config: SdfConfig):
    """(mujoco.MjModel, names) of the robot at T_world_base beside the environment."""
    import mujoco

    if not robot.urdf_path:
        raise ValueError("the robot model has no URDF path to build the simulation from")
    text = open(robot.urdf_path).read()
    # package:// URIs resolved against the package dirs; the mimic (finger coupling) is dropped
    def resolve(m):
        rel = m.group(1)
        for d in robot.package_dirs:
            if os.path.isfile(os.path.join(d, rel)):
                return f'filename="{os.path.join(d, rel)}"'
        return f'filename="{rel}"'

    text = re.sub(r'filename="package://([^"]+)"', resolve, text)
    text = re.sub(r"<mimic[^>]*/>", "", text)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "robot.urdf")
        with open(path, "w") as f:
            f.write(text)
        try:
            spec = mujoco.MjSpec.from_file(path)
        except Exception as exc:
            raise ValueError(f"robot.urdf {robot.urdf_path!r}: MuJoCo cannot load it: {exc}") from None
    spec.compiler.fusestatic = False
    spec.compiler.discardvisual = True
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = config.impratio

    arm_joints = [robot.model.names[i] for i in range(1, robot.model.njoints)]
    ee_links = set(robot.config.ee_links)
    root = None
    for body in spec.bodies:
        if body.name == "world":
            continue
        if root is None and body.parent.name == "world":
            root = body
        for j in list(body.joints):
            if j.name not in arm_joints:
                spec.delete(j)  # the fingers (locked in the estimator's model) are welded
        for j in body.joints:
            j.damping = [config.joint_damping] * 3  # per DOF of the joint (one for a hinge)
            j.armature = config.joint_armature
        hand = body.name in ee_links
        for g in body.geoms:
            g.contype = _HAND_BIT if hand else _ARM_BIT
            g.conaffinity = _ENV_BIT | (_ARM_BIT if hand else 0)
            g.friction = [config.friction, 0.005, 0.0001]
            g.solref = [config.solref_timeconst, 1.0]
            if body.name in ("panda_link0", "panda_link1", "panda_link5", "panda_link6", "panda_link7") or (
                    not hand and body.parent.name in ee_links):
                # the base and the links next to the wrist touch the hand only through the
                # kinematic chain; their hulls overlap it at some postures
                g.contype, g.conaffinity = 0, _ENV_BIT
    if root is None:
        raise ValueError(f"{robot.urdf_path}: no root link attached to the world")
    root.pos = np.asarray(T_world_base[:3], dtype=np.float64)
    root.quat = _wxyz(T_world_base[3:])
    ee = spec.body(robot.config.ee_frame)
    if ee is None:
        raise ValueError(f"robot.ee_frame {robot.config.ee_frame!r} is not a body of {robot.urdf_path}")
    ee.add_site(name="ft", pos=[0, 0, 0])
    ee.add_site(name="tip", pos=list(robot.tip_ee))
    spec.add_sensor(name="ft_force", type=mujoco.mjtSensor.mjSENS_FORCE, objtype=mujoco.mjtObj.mjOBJ_SITE,
                    objname="ft")
    spec.add_sensor(name="ft_torque", type=mujoco.mjtSensor.mjSENS_TORQUE, objtype=mujoco.mjtObj.mjOBJ_SITE,
                    objname="ft")
    for name in arm_joints:
        j = spec.joint(name)
        if j is None:
            raise ValueError(f"joint {name!r} of the kinematic model is missing in MuJoCo's model of {robot.urdf_path}")
        effort = float(robot.model.effortLimit[robot.model.joints[robot.model.getJointId(name)].idx_v])
        spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrllimited=True,
                          ctrlrange=[-effort, effort], gainprm=[1.0] + [0.0] * 9, biasprm=[0.0] * 10)
    world = spec.worldbody
    objects = world.add_body(name="environment")
    for i, part in enumerate(collision_parts(env, sdf_config)):
        spec.add_mesh(name=f"env_part{i}", uservert=np.asarray(part.vertices, dtype=np.float32).ravel().tolist(),
                      userface=np.asarray(part.faces, dtype=np.int32).ravel().tolist())
        objects.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"env_part{i}", contype=_ENV_BIT, conaffinity=0,
                         friction=[config.friction, 0.005, 0.0001], solref=[config.solref_timeconst, 1.0],
                         rgba=[0.6, 0.45, 0.3, 1.0])
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    try:
        model = spec.compile()
    except Exception as exc:
        raise ValueError(f"the MuJoCo scene did not compile: {exc}") from None
    return model, arm_joints


@dataclass
class ActionLog:
    """Ground-truth bookkeeping of one action (never shown to the estimator)."""

    sim_time_s: float = 0.0
    max_true_force_n: float = 0.0


class _Abort(Exception):
    pass


class MujocoTouchDriver:
    """Executes SlideCommands (base frame) on the simulated arm; `execute(cmd)` returns the
    action's ContactEvents as the contact detector made them from the raw stream.
    `on_sample(state, phase)`, when given, sees every raw sample (the Zenoh driver publishes it);
    `should_stop()`, when given and true, aborts the action under way (the service is shutting
    down): the arm stops and goes home."""

    def __init__(self, robot: RobotModel, env: Environment, T_world_base_true: np.ndarray, config: MujocoConfig,
                 contact: ContactConfig, sdf_config: SdfConfig, seed: int = 0, on_sample=None,
                 render_dir: str | None = None, should_stop=None):
        import mujoco

        self.robot, self.config = robot, config
        self.T_world_base = np.asarray(T_world_base_true, dtype=np.float64)
        self.model, self.joints = build_scene(robot, env, self.T_world_base, config, sdf_config)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.joints])
        self._dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in self.joints])
        self._act = np.array([m.actuator(n).id for n in self.joints])
        self._ctrl_lo, self._ctrl_hi = m.actuator_ctrlrange[self._act].T
        self._site = m.site("tip").id
        self._sens_f = m.sensor_adr[m.sensor("ft_force").id]
        self._sens_t = m.sensor_adr[m.sensor("ft_torque").id]
        env_body = m.body("environment").id
        self._env_geoms = set(np.nonzero(m.geom_bodyid == env_body)[0].tolist())
        hand_bodies = [m.body(b).id for b in robot.config.ee_links]
        self._hand_geoms = set(np.nonzero(np.isin(m.geom_bodyid, hand_bodies))[0].tolist())
        self.rng = np.random.default_rng(seed)
        # a constant sensor offset, as real F/T sensors have: the tare must remove it
        self._sensor_offset = np.concatenate([self.rng.normal(scale=1.0, size=3), self.rng.normal(scale=0.05, size=3)])
        self.detector = ContactDetector(robot, contact)
        self.on_sample, self.should_stop = on_sample, should_stop
        self.render_dir = render_dir
        self._renderer = None
        self.sim_time_s = 0.0
        self.max_true_force_n = 0.0
        self.last = ActionLog()
        self._passed = 0  # the last point of the joint path being tracked that the arm has passed
        Kt, Kr, z = config.stiffness_trans, config.stiffness_rot, config.damping_ratio
        self._K = np.array([Kt] * 3 + [Kr] * 3)
        # critical damping for ~2 kg at the hand and ~0.05 kg m^2 about it
        self._D = 2.0 * z * np.sqrt(self._K * np.array([2.0] * 3 + [0.05] * 3))
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._contact_force = np.zeros(6)
        self._eps6, self._eye_q = 1e-4 * np.eye(6), np.eye(len(self.joints))
        kq = np.array(config.joint_stiffness, dtype=np.float64)
        if len(kq) != len(self.joints):
            raise ValueError(f"mujoco.joint_stiffness has {len(kq)} values, the arm has {len(self.joints)} joints")
        self._Kq, self._Dq = kq, 2.0 * np.sqrt(kq * 0.3)  # ~0.3 kg m^2 reflected inertia per joint
        self.data.qpos[self._qadr] = robot.q_neutral
        mujoco.mj_forward(m, self.data)
        self._hold(0.3, "tare")  # settle under the controller; the sensor's offset is tared
        self._hold(0.01, "idle")

    # --- the controller -------------------------------------------------------------------
    def _world(self, T_base_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip position, rotation matrix) in the world frame for a hand pose in the base frame."""
        T_world_ee = se3.compose(self.T_world_base, T_base_ee)
        R = se3.as_matrix(T_world_ee)[:3, :3]
        return T_world_ee[:3] + R @ self.robot.tip_ee, R

    def _step(self, p_tip_w: np.ndarray, R_w: np.ndarray, q_posture: np.ndarray, phase: str,
              force_w: np.ndarray | None = None) -> bool:
        """One control period: impedance towards (p_tip_w, R_w), optional feed-forward force at
        the tip (world, N), posture in the nullspace; then the raw sample goes to the detector.
        Returns the detected contact state."""
        import mujoco

        m, d, cfg = self.model, self.data, self.config
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._site)
        J = np.concatenate([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])
        dq = d.qvel[self._dadr]
        q = d.qpos[self._qadr]
        p = d.site_xpos[self._site]
        R = d.site_xmat[self._site].reshape(3, 3)
        # orientation error 0.5 sum_i r_i x rd_i = 0.5 vee(Rd R^T - R Rd^T) (np.cross is slow here)
        S = R_w @ R.T
        e_rot = 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])
        e = np.concatenate([p_tip_w - p, e_rot])
        F = self._K * e - self._D * (J @ dq)
        if force_w is not None:
            F[:3] += force_w
        # nullspace projector I - J^T (J J^T + eps)^-1 J (damped pseudo-inverse)
        null = self._eye_q - J.T @ np.linalg.solve(J @ J.T + self._eps6, J)
        tau = J.T @ F + null @ (cfg.nullspace_stiffness * (q_posture - q) - 2.0 * np.sqrt(cfg.nullspace_stiffness) * dq)
        return self._advance(tau + d.qfrc_bias[self._dadr], phase)

    def _advance(self, tau: np.ndarray, phase: str) -> bool:
        """Apply joint torques for one step; the sample goes to the detector, whose contact
        state is returned; the force and time limits abort the action."""
        import mujoco

        m, d, cfg = self.model, self.data, self.config
        d.ctrl[self._act] = np.clip(tau, self._ctrl_lo, self._ctrl_hi)
        mujoco.mj_step(m, d)
        self.last.sim_time_s += cfg.timestep
        hand_f, arm_f = self._true_contact_forces()
        self.last.max_true_force_n = max(self.last.max_true_force_n, hand_f + arm_f)
        state = self._sample()
        if self.on_sample is not None:
            self.on_sample(state, phase)
        contact = self.detector.update(state)
        # nothing stops the retract: moving away from a contact never makes it worse, and the way
        # back is finite and must end at home, where the next action starts from
        if phase != "retract":
            if self.detector.overload:
                raise _Abort(f"force limit ({self.detector.peak_force:.1f} N > {self.detector.config.force_limit:g} N)")
            if arm_f > cfg.arm_collision_force:
                raise _Abort(f"arm collision ({arm_f:.1f} N on the arm's links)")
            if self.last.sim_time_s > cfg.max_action_time:
                raise _Abort(f"took longer than {cfg.max_action_time:g} s")
            if self.should_stop is not None and self.should_stop():
                raise _Abort("stopped: the driver is shutting down")
        return contact

    def _step_joints(self, q_target: np.ndarray, phase: str) -> bool:
        """One control period of joint impedance (free-space moves)."""
        d = self.data
        tau = self._Kq * (q_target - d.qpos[self._qadr]) - self._Dq * d.qvel[self._dadr] + d.qfrc_bias[self._dadr]
        return self._advance(tau, phase)

    def _true_contact_forces(self) -> tuple[float, float]:
        """Summed contact force magnitudes between the environment and (the hand, the arm's
        other links), N: ground truth, for the reflex and the statistics only."""
        import mujoco

        hand = arm = 0.0
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = c.geom1 in self._env_geoms, c.geom2 in self._env_geoms
            if g1 == g2:
                continue
            mujoco.mj_contactForce(self.model, self.data, i, self._contact_force)
            f = float(np.linalg.norm(self._contact_force[:3]))
            if (c.geom2 if g1 else c.geom1) in self._hand_geoms:
                hand += f
            else:
                arm += f
        return hand, arm

    def _sample(self) -> RobotState:
        d, cfg = self.data, self.config
        # MuJoCo's force sensor gives what the child (hand) body exerts on its parent, negated:
        # flipped, it is the load on the sensor in our convention (free space: the hand's weight)
        f = -d.sensordata[self._sens_f:self._sens_f + 3]
        t = -d.sensordata[self._sens_t:self._sens_t + 3]
        wrench = np.concatenate([f, t]) + self._sensor_offset
        wrench += np.concatenate([self.rng.normal(scale=cfg.wrench_noise_force, size=3),
                                  self.rng.normal(scale=cfg.wrench_noise_torque, size=3)])
        q = d.qpos[self._qadr] + self.rng.normal(scale=cfg.encoder_noise, size=len(self._qadr))
        tau = d.actuator_force[self._act] + self.rng.normal(scale=cfg.torque_noise, size=len(self._act))
        return RobotState(float(d.time), q, d.qvel[self._dadr].copy(), tau, wrench)

    def stats(self) -> dict:
        """Run statistics for result.json: the largest external force the detector measured
        (what the force limit acts on), the true peak contact force, simulated time."""
        return {"max_contact_force_n": self.detector.max_force, "max_true_contact_force_n": self.max_true_force_n,
                "sim_time_s": self.sim_time_s}

    # --- motions ----------------------------------------------------------------------------
    def _tip_world(self) -> np.ndarray:
        return self.data.site_xpos[self._site].copy()

    def _q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def _hold(self, duration: float, phase: str) -> None:
        """Stay where the hand is (joint impedance at the current angles)."""
        self.detector.set_phase(phase)
        q = self._q()
        for _ in range(int(round(duration / self.config.timestep))):
            self._step_joints(q, phase)

    def _split(self, path: np.ndarray, slow_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(fast part, slow part) of a joint path, the slow part the last `slow_distance` (m) of the
        hand's travel (its frame's origin)."""
        p = np.stack([self.robot.fk_rotation_translation(q)[1] for q in path])
        to_go = np.concatenate([np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1)[::-1])[::-1], [0.0]])
        k = min(int(np.argmax(to_go <= slow_distance)), len(path) - 2)  # the slow part at least one step
        return path[:k + 1], path[k:]

    def _move_joints(self, path: np.ndarray, speed: float, phase: str, stop_on_contact: bool) -> int | None:
        """Track a joint path (joint impedance), timed so that the tip moves at about `speed`;
        then settle. Returns None, or the last path point it passed when it stopped on a contact: then
        it holds the measured pose, so that the target does not keep pushing into the object."""
        cfg = self.config
        if len(path) < 2:  # nothing to move along (all of a transit slow, or all fast)
            return None
        tips = np.stack([self.robot.fk_rotation_translation(q)[1] for q in path])
        # segment lengths: the tip's travel, or the joints' at 0.2 m of lever where the tip barely moves
        seg = np.maximum(np.linalg.norm(np.diff(tips, axis=0), axis=1),
                         np.max(np.abs(np.diff(path, axis=0)), axis=1) * 0.2)
        t_knots = np.concatenate([[0.0], np.cumsum(seg / speed)])
        total = max(t_knots[-1], 0.05)
        steps = int(np.ceil(total / cfg.timestep))
        self.detector.set_phase(phase)
        for k in range(1, steps + 1):
            s = 0.5 - 0.5 * np.cos(np.pi * k / steps)  # smooth start and stop
            t = s * t_knots[-1]
            i = min(int(np.searchsorted(t_knots, t, side="right")) - 1, len(path) - 2)
            f = 0.0 if t_knots[i + 1] == t_knots[i] else (t - t_knots[i]) / (t_knots[i + 1] - t_knots[i])
            self._passed = i
            if self._step_joints((1 - f) * path[i] + f * path[i + 1], phase) and stop_on_contact:
                self._stop(phase)
                return i
        for _ in range(int(_SETTLE_MAX / cfg.timestep)):
            if np.max(np.abs(self._q() - path[-1])) < 1e-3 and np.max(np.abs(self.data.qvel)) < 0.01:
                break
            if self._step_joints(path[-1], phase) and stop_on_contact:
                self._stop(phase)
                return len(path) - 1
        return None

    def _stop(self, phase: str) -> None:
        """After a collision: hold where the arm is now, not where its target was."""
        q = self._q()
        for _ in range(int(_STOP_HOLD / self.config.timestep)):
            self._step_joints(q, phase)

    def _move_cartesian(self, T_from: np.ndarray, T_to: np.ndarray, q_posture: np.ndarray, speed: float,
                        phase: str, stop_on_contact: bool) -> bool:
        """Tip target along the straight line between two base-frame hand poses of the same
        orientation (Cartesian impedance). Returns True if it stopped on a contact."""
        (p0, R), (p1, _) = self._world(T_from), self._world(T_to)
        steps = int(np.ceil(max(float(np.linalg.norm(p1 - p0)) / speed, 0.05) / self.config.timestep))
        self.detector.set_phase(phase)
        for k in range(1, steps + 1):
            s = k / steps
            if self._step((1 - s) * p0 + s * p1, R, q_posture, phase) and stop_on_contact:
                return True
        return False

    def _render(self, tag: str) -> None:
        if not self.render_dir:
            return
        try:
            import mujoco
            import PIL.Image

            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, self.config.render_height, self.config.render_width)
            self._renderer.update_scene(self.data)
            os.makedirs(self.render_dir, exist_ok=True)
            PIL.Image.fromarray(self._renderer.render()).save(
                os.path.join(self.render_dir, f"action{self.detector.action:03d}-{tag}.png"))
        except Exception as exc:  # no EGL/OSMesa here: rendering is optional
            log.warning("rendering disabled: %s", exc)
            self.render_dir = None

    # --- one action --------------------------------------------------------------------------
    def execute(self, cmd: SlideCommand) -> ContactEvents:
        """From home: transit to the start (joint space, along the planner's waypoints), tare,
        approach along -n under Cartesian impedance until the detector sees contact, slide,
        retract and go home. Commands the arm cannot follow are refused before it moves."""
        cfg, robot, det = self.config, self.robot, self.detector
        self.last = ActionLog()
        n, d = np.asarray(cmd.n_base, dtype=np.float64), np.asarray(cmd.slide_base, dtype=np.float64)
        lead = robot.tip_ee if cmd.lead_ee is None else cmd.lead_ee
        pose = lambda p: ee_pose_for_tip(p, cmd.quat_base_ee, lead)  # noqa: E731
        det.begin(cmd.action, cmd.event_spacing)
        r = np.asarray(cmd.r_base, dtype=np.float64)
        T_start, T_far = pose(r + cmd.standoff * n), pose(r - cmd.overshoot * n)
        way = transit_waypoints(robot.T_base_home, T_start, n, cmd.via_base)
        transit = transit_joint_path(robot, way, cmd.q_start)
        if transit is None:
            return det.finish("refused: start pose unreachable")
        q_contact = robot.ik(pose(r), transit[-1])
        if q_contact is None:
            return det.finish("refused: contact pose unreachable")
        far, near = self._split(transit, cmd.slow_distance)
        status, way_back = "touched", None
        try:
            self._hold(det.config.tare_time + 0.05, "tare")
            for leg, speed in ((far, cfg.transit_speed), (near, cfg.near_speed)):
                reason = "contact on the way to the start"
                try:
                    stopped = self._move_joints(leg, speed, "transit", True)
                except _Abort as exc:  # the force limit or the arm's collision reflex
                    stopped, reason = self._passed, f"{exc} on the way to the start"
                if stopped is not None:
                    # back out the way it came, which was free, from the path point nearest to where
                    # the arm is: it lags its target, and the points it has not reached are in the object
                    passed = np.concatenate([far, near[: stopped + 1]]) if leg is near else far[: stopped + 1]
                    q_now = self._q()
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
                status = "missed"
        except _Abort as exc:
            status = f"aborted: {exc}"
        events = det.finish(status)
        self._retract(n, T_start, transit, way_back)
        self.sim_time_s += self.last.sim_time_s
        self.max_true_force_n = max(self.max_true_force_n, self.last.max_true_force_n)
        log.info("action %d: %s, %d events, %.1f s simulated, true peak contact force %.1f N", cmd.action, status,
                 events.count, self.last.sim_time_s, self.last.max_true_force_n)
        return events

    def _slide(self, cmd: SlideCommand, n: np.ndarray, d: np.ndarray, q_posture: np.ndarray) -> None:
        """Press along -n with a constant force while the tangential target moves along d; stop
        when the detector loses contact, the hand sinks past the touch height, the hand is pushed
        against something (slide_stop_force), or at max_slide."""
        cfg = self.config
        Rb = se3.as_matrix(self.T_world_base)[:3, :3]
        n_w, d_w = Rb @ n, Rb @ d
        p_touch = self._tip_world()
        R = self.data.site_xmat[self._site].reshape(3, 3).copy()
        press = -cfg.press_force * n_w
        self.detector.set_phase("slide")

        def target(s):
            # along n the target follows the tip, so that the impedance adds nothing there and
            # the pressing force is the feed-forward alone
            return p_touch + s * d_w + ((self._tip_world() - p_touch) @ n_w) * n_w

        for _ in range(int(_PRESS_HOLD / cfg.timestep)):
            self._step(target(0.0), R, q_posture, "slide", press)
        steps = int(np.ceil(cmd.max_slide / cfg.slide_speed / cfg.timestep))
        for k in range(1, steps + 1):
            self._step(target(k / steps * cmd.max_slide), R, q_posture, "slide", press)
            if (self.detector.lost or (self._tip_world() - p_touch) @ n_w < -_MAX_DROP
                    or self.detector.force > cfg.slide_stop_force):
                return

    def _retract(self, n: np.ndarray, T_start: np.ndarray, way_in: np.ndarray, way_back: np.ndarray | None) -> None:
        """Back the way the hand came, which was free: after a collision on the way in, along
        `way_back` (slowly: it starts at the object); else along n to the start's distance from
        the surface, across to the start (a slide moved it sideways), then the transit reversed.
        Contacts, the force limits and the action's time limit do not stop it: it moves away from
        the object, and the next action starts at home."""
        robot, cfg = self.robot, self.config
        # the action's events are out: the way home starts from a fresh detector state
        self.detector.begin(self.detector.action, self.detector.spacing)
        if way_back is not None:  # slowly off the object, then at transit speed
            home_side, near_side = self._split(way_back[::-1], TRANSIT_BACKOFF)
            self._move_joints(near_side[::-1], cfg.near_speed, "retract", False)
            self._move_joints(home_side[::-1], cfg.transit_speed, "retract", False)
            return
        q_now = self._q()
        T_now = robot.fk(q_now)
        lift = max(0.05, float((T_start[:3] - T_now[:3]) @ n))
        T_up = np.concatenate([T_now[:3] + lift * n, T_now[3:]])
        self._move_cartesian(T_now, T_up, q_now, 0.05, "retract", False)
        self._move_cartesian(T_up, T_start, way_in[-1], 0.05, "retract", False)
        self._move_joints(np.concatenate([self._q()[None], way_in[::-1]]), cfg.transit_speed, "retract", False)
