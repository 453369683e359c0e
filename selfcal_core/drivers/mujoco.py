"""The MuJoCo physics driver: the Panda (the URDF the estimator's kinematics use) at the hidden
true base pose beside the environment, as an `ArmBackend` (scene, physics, sensors) under the
shared touch-and-slide skill (`skill.TouchSlideSkill`: the impedance law, the motions, the
limits). It reports only what a real arm would -- the raw stream of encoders, joint torques and
the wrist force/torque sensor, with noise -- and the contact detector turns that stream into the
action's Z_t. The truth stays inside this module; its control frame is MuJoCo's world.

Scene choices (measured with MuJoCo 4.0.1):
- The URDF is loaded with `fusestatic` off, or the hand is fused into link 7 and cannot carry
  the sensor; the fingers are welded closed (the estimator's hand model has them closed); the
  mimic equality is dropped; torque motors with the URDF's effort limits are added, and joint
  damping and armature set to realistic values (the URDF's 0.003 damping is not).
- The robot collides with the environment only, plus the hand with the upper arm (self-
  collision): hand/link7 contacts are not filtered by MuJoCo's parent rule and would load the
  sensor. The environment collides through exact convex parts (or a CoACD decomposition of a
  user mesh): MuJoCo would otherwise take a mesh's convex hull, and the table would have no
  space under it. A hand mesh whose hull stands off it by more than convex.PIECE_TOLERANCE
  meets the environment through its convex pieces (the arm still meets its hull).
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

import numpy as np
import trimesh

from .. import se3
from ..config import ContactConfig, MujocoConfig, SdfConfig
from ..convex import convex_pieces
from ..environment import Environment, collision_parts
from ..robot import RobotModel, urdf_text
from ..types import RobotState
from .skill import TorqueImpedance, TouchSlideSkill

__all__ = ["MujocoArm", "MujocoTouchDriver", "build_scene", "make"]

log = logging.getLogger(__name__)

_ENV_BIT, _ARM_BIT, _HAND_BIT = 1, 2, 4


def _wxyz(q_xyzw):
    """MuJoCo quaternions are w first."""
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], dtype=np.float64)


def build_scene(robot: RobotModel, env: Environment, T_world_base: np.ndarray, config: MujocoConfig,
                sdf_config: SdfConfig):
    """(mujoco.MjModel, names) of the robot at T_world_base beside the environment."""
    import mujoco

    if not robot.urdf_path:
        raise ValueError("the robot model has no URDF path to build the simulation from")
    text = urdf_text(robot.urdf_path, robot.package_dirs)
    # the mimic (finger coupling) is dropped: the fingers are welded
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
    # every geom that touches the object: the robot's links, the tool, the object's parts
    friction, solref = [config.friction, 0.005, 0.0001], [config.solref_timeconst, 1.0]
    ee_links = set(robot.config.ee_links)
    pieces: dict[str, list[str]] = {}  # a hand mesh -> the names of its convex pieces' meshes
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
            # MuJoCo >= 4.1 reads damping as polynomial coefficients of the velocity (linear,
            # quadratic, cubic): the link-side torques the sensors report subtract linear only
            j.damping = [config.joint_damping] + [0.0] * (len(j.damping) - 1)
            j.armature = config.joint_armature
        hand = body.name in ee_links
        for g in body.geoms:
            g.contype = _HAND_BIT if hand else _ARM_BIT
            g.conaffinity = _ENV_BIT | (_ARM_BIT if hand else 0)
            g.friction, g.solref = friction, solref
        if hand:
            for g in list(body.geoms):
                if g.type == mujoco.mjtGeom.mjGEOM_MESH:
                    _touch_by_pieces(spec, body, g, _mesh_pieces(spec, g.meshname, pieces), friction, solref)
    if root is None:
        raise ValueError(f"{robot.urdf_path}: no root link attached to the world")
    # the hand touches exactly the links the planner keeps it from (RobotModel.self_collision)
    checked = set(robot.self_collision.pairs)
    hand_links = ee_links | ({robot.config.ee_frame} if robot.tool_mesh is not None else set())
    arm_links = [b.name for b in spec.bodies if b.name != "world" and b.name not in hand_links and b.geoms]
    for hand_link in hand_links:
        for link in arm_links:
            if (hand_link, link) not in checked:
                spec.add_exclude(bodyname1=hand_link, bodyname2=link)
    root.pos = np.asarray(T_world_base[:3], dtype=np.float64)
    root.quat = _wxyz(T_world_base[3:])
    ee = spec.body(robot.config.ee_frame)
    if ee is None:
        raise ValueError(f"robot.ee_frame {robot.config.ee_frame!r} is not a body of {robot.urdf_path}")
    if robot.tool_mesh is not None:  # robot.ee_mesh, on the ee body
        _add_mesh(spec, "tool", robot.tool_mesh)
        tool = ee.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="tool", contype=_HAND_BIT,
                           conaffinity=_ENV_BIT | _ARM_BIT, friction=friction, solref=solref)
        _touch_by_pieces(spec, ee, tool, _mesh_pieces(spec, "tool", pieces, robot.tool_mesh), friction, solref)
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
        _add_mesh(spec, f"env_part{i}", part)
        objects.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"env_part{i}", contype=_ENV_BIT, conaffinity=0,
                         friction=friction, solref=solref,
                         rgba=[0.6, 0.45, 0.3, 1.0])
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    try:
        model = spec.compile()
    except Exception as exc:
        raise ValueError(f"the MuJoCo scene did not compile: {exc}") from None
    return model, arm_joints


def _add_mesh(spec, name: str, mesh) -> None:
    spec.add_mesh(name=name, uservert=np.asarray(mesh.vertices, dtype=np.float32).ravel().tolist(),
                  userface=np.asarray(mesh.faces, dtype=np.int32).ravel().tolist())


def _mesh_pieces(spec, name: str, done: dict[str, list[str]], mesh=None) -> list[str]:
    """The names of the meshes of the convex pieces of mesh asset `name` (its file's triangles
    scaled, or `mesh`), added once; [] where its hull is within PIECE_TOLERANCE of it."""
    if name not in done:
        if mesh is None:
            asset = spec.mesh(name)
            mesh = trimesh.load(asset.file, force="mesh")
            mesh.apply_scale(np.asarray(asset.scale, dtype=np.float64))
        parts = convex_pieces(mesh, f"the hand's mesh {name!r}")
        done[name] = [] if len(parts) == 1 else [f"{name}_piece{i}" for i in range(len(parts))]
        for piece_name, part in zip(done[name], parts):
            _add_mesh(spec, piece_name, part)
    return done[name]


def _touch_by_pieces(spec, body, geom, piece_meshes: list[str], friction, solref) -> None:
    """The environment touches a concave hand geom's convex pieces (MuJoCo would collide it as its
    hull); the arm still meets its hull, which is what RobotModel.self_collision checks."""
    import mujoco

    if not piece_meshes:
        return
    geom.conaffinity = _ARM_BIT
    for name in piece_meshes:
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, pos=list(geom.pos), quat=list(geom.quat),
                      contype=_HAND_BIT, conaffinity=_ENV_BIT, friction=friction, solref=solref, group=geom.group)


_NOISE_BLOCK = 1000  # samples of sensor noise drawn at once (1 s at 1 kHz)


def _index(ids: list[int]) -> slice | np.ndarray:
    """MuJoCo addresses as a slice where they are consecutive (an arm's joints usually are):
    a slice reads a view, an index array a copy, at every 1 kHz step."""
    ids = np.asarray(ids, dtype=np.intp)
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return slice(int(ids[0]), int(ids[0]) + len(ids))
    return ids


class MujocoArm:
    """The simulated arm as an `ArmBackend`: the impedance law's joint torques (`TorqueImpedance`),
    one 1 ms MuJoCo step, the noisy raw sample out. Its collision reflex fires on force on the arm's links other than the hand
    (`mujoco.arm_collision_force`); it keeps the true peak contact force of each action and of
    the run (ground truth, for the statistics only)."""

    def __init__(self, robot: RobotModel, env: Environment, T_world_base_true: np.ndarray, config: MujocoConfig,
                 sdf_config: SdfConfig, seed: int = 0, render_dir: str | None = None):
        import mujoco

        self.robot, self.config = robot, config
        self.timestep = config.timestep
        self.T_world_base = np.asarray(T_world_base_true, dtype=np.float64)
        self._R_world_base = se3.as_matrix(self.T_world_base)[:3, :3]
        self.model, self.joints = build_scene(robot, env, self.T_world_base, config, sdf_config)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = _index([m.jnt_qposadr[m.joint(n).id] for n in self.joints])
        self._dadr = _index([m.jnt_dofadr[m.joint(n).id] for n in self.joints])
        self._act = _index([m.actuator(n).id for n in self.joints])
        self._ctrl_lo, self._ctrl_hi = m.actuator_ctrlrange[self._act].T
        self._site = m.site("tip").id
        f_adr, t_adr = m.sensor_adr[m.sensor("ft_force").id], m.sensor_adr[m.sensor("ft_torque").id]
        assert t_adr == f_adr + 3, "build_scene adds the wrist's torque sensor right after its force sensor"
        self._wrench_adr = slice(int(f_adr), int(f_adr) + 6)
        env_body = m.body("environment").id
        self._env_geoms = set(np.nonzero(m.geom_bodyid == env_body)[0].tolist())
        # the hand as the wrist sensor feels it (RobotModel.sensed_links: the ee body and what
        # hangs from it). A contact on any other link loads the arm's joints only, and it is the
        # arm's reflex that must stop it, as on a real arm
        below = [b for b in range(m.nbody) if m.body(b).name in robot.sensed_links]
        self._hand_geoms = set(np.nonzero(np.isin(m.geom_bodyid, below))[0].tolist())
        self.rng = np.random.default_rng(seed)
        # a constant sensor offset, as real F/T sensors have: the tare must remove it
        sensor_offset = np.concatenate([self.rng.normal(scale=1.0, size=3), self.rng.normal(scale=0.05, size=3)])
        # and on the joint torque sensors, from a stream of its own: the other noise stays as it was
        torque_offset = np.random.default_rng((seed, 1)).normal(scale=config.torque_bias, size=robot.nq)
        # what each sample's readings are off by (wrench force, torque, encoders, joint torques):
        # the constant offsets, and the scale of the noise about them
        self._offsets = np.concatenate([sensor_offset, np.zeros(robot.nq), torque_offset])
        self._noise_scale = np.repeat([config.wrench_noise_force, config.wrench_noise_torque, config.encoder_noise,
                                       config.torque_noise], [3, 3, robot.nq, robot.nq])
        self._off_block, self._off_row = np.zeros((0, len(self._offsets))), 0  # (_NOISE_BLOCK, 12 + 2 nq) drawn
        self.render_dir = render_dir
        self._renderer = None
        self.max_true_force_n = 0.0  # over the run
        self.action_true_force_n = 0.0  # over the action under way
        self._arm_force_n = 0.0  # on the arm's other links at the last step
        self._arm_link = ""  # the link of those that took the most of it
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._contact_force = np.zeros(6)
        self.law = TorqueImpedance(config, robot.nq)
        self.data.qpos[self._qadr] = robot.q_neutral
        mujoco.mj_forward(m, self.data)

    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def dq(self) -> np.ndarray:
        return self.data.qvel[self._dadr].copy()

    def tip(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self._site], self.data.site_xmat[self._site].reshape(3, 3)

    def _jacobian(self) -> np.ndarray:
        import mujoco

        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self._site)
        return np.concatenate([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])

    def _bias(self) -> np.ndarray:
        return self.data.qfrc_bias[self._dadr]

    def track_joints(self, q_target: np.ndarray) -> RobotState:
        return self._step(self.law.joints(self.q(), self.dq(), q_target, self._bias()))

    def track_cartesian(self, p_tip, R_tip, q_posture, force) -> RobotState:
        p, R = self.tip()
        tau = self.law.cartesian(self._jacobian(), self.q(), self.dq(), p, R, p_tip, R_tip, q_posture, force,
                                 self._bias())
        return self._step(tau)

    def to_control(self, T_base_ee: np.ndarray, lead_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        T_world_ee = se3.compose(self.T_world_base, T_base_ee)
        R = se3.as_matrix(T_world_ee)[:3, :3]
        return T_world_ee[:3] + R @ lead_ee, R

    def rotate(self, v_base: np.ndarray) -> np.ndarray:
        return self._R_world_base @ v_base

    def begin_action(self) -> None:
        self.action_true_force_n = 0.0

    def _step(self, tau: np.ndarray) -> RobotState:
        import mujoco

        d = self.data
        d.ctrl[self._act] = np.minimum(np.maximum(tau, self._ctrl_lo), self._ctrl_hi)  # (np.clip costs more)
        mujoco.mj_step(self.model, d)
        hand_f, self._arm_force_n, self._arm_link = self._true_contact_forces()
        self.action_true_force_n = max(self.action_true_force_n, hand_f + self._arm_force_n)
        self.max_true_force_n = max(self.max_true_force_n, self.action_true_force_n)
        return self._sample()

    def collision(self) -> str | None:
        if self._arm_force_n > self.config.arm_collision_force:
            return f"arm collision ({self._arm_force_n:.1f} N on the arm's links, most on {self._arm_link})"
        return None

    def _true_contact_forces(self) -> tuple[float, float, str]:
        """Summed contact force magnitudes between the environment and (the hand, the arm's
        other links), N, and the arm link with the largest: ground truth, for the reflex and the
        statistics only."""
        import mujoco

        hand = arm = most = 0.0
        link = ""
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            g1, g2 = c.geom1 in self._env_geoms, c.geom2 in self._env_geoms
            if g1 == g2:
                continue
            mujoco.mj_contactForce(self.model, self.data, i, self._contact_force)
            f = float(np.linalg.norm(self._contact_force[:3]))
            geom = c.geom2 if g1 else c.geom1
            if geom in self._hand_geoms:
                hand += f
            else:
                arm += f
                if f > most:
                    most, link = f, self.model.body(int(self.model.geom_bodyid[geom])).name
        return hand, arm, link

    def _sample(self) -> RobotState:
        d, cfg, nq = self.data, self.config, self.robot.nq
        off = self._next_offsets()
        # MuJoCo's force sensor gives what the child (hand) body exerts on its parent, negated:
        # flipped, it is the load on the sensor in our convention (free space: the hand's weight)
        wrench = off[:6] - d.sensordata[self._wrench_adr]
        q = off[6:6 + nq] + d.qpos[self._qadr]
        # link-side torque sensors, as a Franka's: behind the gear, so the rotor's inertia and the
        # joint's damping (MuJoCo's armature and damping) are not in what they measure
        dq = d.qvel[self._dadr].copy()
        tau = (off[6 + nq:] + d.actuator_force[self._act] - cfg.joint_armature * d.qacc[self._dadr]
               - cfg.joint_damping * dq)
        return RobotState(float(d.time), q, dq, tau, wrench)

    def _next_offsets(self) -> np.ndarray:
        """(12 + 2 nq,) what one sample's readings are off by, the sensors' offsets and noise,
        drawn _NOISE_BLOCK samples at a time: a generator call a sample costs more than
        MuJoCo's step."""
        if self._off_row == len(self._off_block):
            draws = self.rng.standard_normal((_NOISE_BLOCK, len(self._noise_scale)))
            self._off_block, self._off_row = self._offsets + draws * self._noise_scale, 0
        self._off_row += 1
        return self._off_block[self._off_row - 1]

    def close(self) -> None:
        """Nothing to release: the model lives in this process."""

    def halt(self) -> None:
        """A simulation has nothing to stop: the skill's fault ends the run."""

    def render(self, name: str) -> None:
        if not self.render_dir:
            return
        try:
            import mujoco
            import PIL.Image

            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.model, self.config.render_height, self.config.render_width)
            self._renderer.update_scene(self.data)
            os.makedirs(self.render_dir, exist_ok=True)
            PIL.Image.fromarray(self._renderer.render()).save(os.path.join(self.render_dir, f"{name}.png"))
        except Exception as exc:  # no EGL/OSMesa here: rendering is optional
            log.warning("rendering disabled: %s", exc)
            self.render_dir = None


class MujocoTouchDriver(TouchSlideSkill):
    """The touch-and-slide skill on the simulated arm at the true base pose."""

    def __init__(self, robot: RobotModel, env: Environment, T_world_base_true: np.ndarray, config: MujocoConfig,
                 contact: ContactConfig, sdf_config: SdfConfig, seed: int = 0, on_sample=None,
                 render_dir: str | None = None, should_stop=None):
        arm = MujocoArm(robot, env, T_world_base_true, config, sdf_config, seed, render_dir)
        super().__init__(arm, robot, config, contact, on_sample, should_stop)

    def execute(self, cmd):
        events = super().execute(cmd)
        log.info("action %d: true peak contact force %.1f N", cmd.action, self.arm.action_true_force_n)
        return events

    def stats(self) -> dict:
        """The skill's statistics and the true peak contact force of the run (N)."""
        return {**super().stats(), "max_true_contact_force_n": self.arm.max_true_force_n}


def make(ctx) -> MujocoTouchDriver:
    """The registry's factory (`drivers.DRIVERS`)."""
    c = ctx.config
    return MujocoTouchDriver(ctx.robot, ctx.env, ctx.T_world_base_true, c.mujoco, c.contact, c.sdf, ctx.seed,
                             on_sample=ctx.on_sample, render_dir=ctx.render_dir, should_stop=ctx.should_stop)
