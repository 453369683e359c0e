"""`selfcal sim-robot`: franky-sim (a Franka FR3 that speaks the libfranka network protocol, with
MuJoCo behind it) on 127.0.0.1, with the environment's convex parts in its scene, so that the
real Franka driver runs end to end without hardware.

franky-sim's robot stands at its world origin and takes a position only, so the environment is
placed at T_base_world, the inverse of the true base pose, and its floor with it. The fingers
start closed, as the estimator's hand model has them. The simulator keeps the ground truth the
driver must not see: the true peak contact force between the robot and the environment, written
to `truth_path` (JSON) whenever it grows, for tests and benchmarks to hold the driver to the
force limit. `fault="reflex"` makes the robot report a reflex with an error from the start, as
a real robot does after a collision, to exercise the driver's refusal."""

from __future__ import annotations

import json
import logging
import os
import xml.etree.ElementTree as ET

import numpy as np

from selfcal_core import se3
from selfcal_core.config import SdfConfig
from selfcal_core.environment import Environment, collision_parts

__all__ = ["FAULTS", "SimRobot"]

log = logging.getLogger(__name__)

FAULTS = ("reflex",)


def _fmt(values) -> str:
    return " ".join(f"{v:.9g}" for v in np.ravel(values))


class SimRobot:
    """The simulator and its protocol server; `serve(stop)` runs it at real time until stop()."""

    def __init__(self, env: Environment, T_world_base: np.ndarray, sdf_config: SdfConfig, hostname: str = "127.0.0.1",
                 truth_path: str | None = None, fault: str | None = None, friction: float = 0.3,
                 solref_timeconst: float = 0.04):
        try:
            import franky_sim
            from franky_sim.mujoco_simulator import MujocoSimulator
        except ImportError:
            raise RuntimeError("selfcal sim-robot needs franky-sim: pip install 'selfcal[sim-robot]'") from None
        if fault is not None and fault not in FAULTS:
            raise ValueError(f"fault {fault!r}: expected one of {', '.join(FAULTS)}")
        self._franky_sim, self.hostname, self.truth_path, self.fault = franky_sim, hostname, truth_path, fault
        self.sim = MujocoSimulator()
        self.sim.init()
        T_base_world = se3.inverse(np.asarray(T_world_base, dtype=np.float64))
        scene, world = self.sim.scene, self.sim.worldbody
        asset = scene.find("asset")
        body = ET.SubElement(world, "body", name="environment", pos=_fmt(T_base_world[:3]),
                             quat=_fmt([T_base_world[6], *T_base_world[3:6]]))
        for i, part in enumerate(collision_parts(env, sdf_config)):
            ET.SubElement(asset, "mesh", name=f"env_part{i}", vertex=_fmt(part.vertices), face=_fmt(part.faces))
            # the contact of the MuJoCo driver's scene (mujoco.friction, mujoco.solref_timeconst): as
            # compliant as rubber finger pads on a table, where MuJoCo's default bounces the hand off
            # on the touch; the priority makes these values the pair's
            ET.SubElement(body, "geom", name=f"env_part{i}", type="mesh", mesh=f"env_part{i}", rgba="0.6 0.45 0.3 1",
                          friction=f"{friction:g} 0.005 0.0001", solref=f"{solref_timeconst:g} 1", priority="1")
        for geom in world.findall("geom"):
            if geom.get("name") == "ground":  # the floor is the world's z = 0, not the base's
                geom.set("pos", _fmt(T_base_world[:3]))
                geom.set("quat", _fmt([T_base_world[6], *T_base_world[3:6]]))
        self.robot = self.sim.add_robot(initial_hand_width=0.0)
        self._link_side_torques()
        self.max_true_force_n = 0.0
        self._written = -1.0
        self._tau_ext = np.zeros(7)  # N m, the robot's external-torque estimate (filtered)
        self._rng = np.random.default_rng(0)
        self._robot_bodies: set[int] | None = None
        self._bodies: tuple[str, str] | None = None  # the pair of the largest single contact force
        self.sim.register_post_step_callback(self._truth)
        self._external_torque_state(fault == "reflex")
        self.server = franky_sim.SimulationServer(self.sim, hostname_candidates=[hostname])
        self.server.init()
        m = self.sim.model
        self._env_geoms = {m.geom(f"env_part{i}").id for i in range(len(body.findall("geom")))}
        self._write_truth()

    def _link_side_torques(self) -> None:
        """tau_J as a Franka's link-side torque sensors measure it: franky-sim reports the applied
        motor torques, with the joints' friction, damping and rotor inertia (MuJoCo's frictionloss,
        damping, armature) in them, which a real arm's sensors, behind the gears, do not see."""
        import mujoco
        from franky_sim.base_simulator import InnerRobotState

        robot, plain = self.robot, self.robot._get_state

        def measured():
            s = plain()
            m, d = self.sim.model, self.sim.data
            if d is None:
                return s
            dofs = robot._dof_addrs
            friction = np.zeros(m.nv)
            rows = np.nonzero(d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)[0]
            np.add.at(friction, d.efc_id[rows], d.efc_force[rows])
            tau = (np.asarray(s.tau_j) + d.qfrc_passive[dofs] + friction[dofs]
                   - m.dof_armature[dofs] * d.qacc[dofs])
            return InnerRobotState(s.q, s.dq, tuple(float(t) for t in tau))

        robot._get_state = measured

    def _external_torque_state(self, reflex: bool) -> None:
        """The robot's state with tau_ext_hat_filtered as a Franka estimates it (franky-sim reports
        tau_J there): J^T of the contact forces on the arm, with noise, low-pass filtered. With
        `reflex`, it also reports a reflex and a collision error, as after a real collision."""
        from franky_sim.franka_robot_protocol import RobotMode
        from franky_sim.franka_robot_server import FrankaRobotServer

        plain = FrankaRobotServer.robot_state.fget
        errors = (True,) + (False,) * 40  # the first error flag: a joint position limit violation
        sim = self

        def state(server):
            s = plain(server).replace(tau_ext_hat_filtered=tuple(float(t) for t in sim._tau_ext))
            return s.replace(robot_mode=RobotMode.kReflex, current_errors=errors, last_motion_errors=errors) \
                if reflex else s

        FrankaRobotServer.robot_state = property(state)

    def _arm_bodies(self, m) -> set[int]:
        """The bodies of the arm, the hand and the fingers: the first arm joint's body and below."""
        root = int(m.dof_bodyid[self.robot._dof_addrs[0]])
        bodies = set()
        for b in range(m.nbody):
            a = b
            while a > 0 and a != root:
                a = int(m.body_parentid[a])
            if a == root:
                bodies.add(b)
        return bodies

    def _truth(self, sim) -> None:
        import mujoco

        m, d = sim.model, sim.data
        if self._robot_bodies is None:
            self._robot_bodies = self._arm_bodies(m)
        dofs = self.robot._dof_addrs
        total, f6 = 0.0, np.zeros(6)
        tau = np.zeros(len(dofs))
        jacp = np.zeros((3, m.nv))
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            on1, on2 = b1 in self._robot_bodies, b2 in self._robot_bodies
            if on1 == on2:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            force = float(np.linalg.norm(f6[:3]))
            total += force  # the arm against anything not itself: the object, its own base, the floor
            if force > self.max_true_force_n:
                self._bodies = (m.body(b1).name, m.body(b2).name)
            # the force on geom2 along the contact frame's rows; the arm's share of it in joint space
            f_world = np.asarray(c.frame).reshape(3, 3).T @ f6[:3] * (1.0 if on2 else -1.0)
            mujoco.mj_jac(m, d, jacp, None, c.pos, b2 if on2 else b1)
            tau += jacp[:, dofs].T @ f_world
        # the robot's estimate: noisy (0.05 N m), filtered over 5 ms
        noisy = tau + self._rng.normal(scale=0.05, size=len(tau))
        a = m.opt.timestep / (0.005 + m.opt.timestep)
        self._tau_ext = self._tau_ext + a * (noisy - self._tau_ext)
        if total > self.max_true_force_n:
            self.max_true_force_n = total
            if total > self._written + 0.5:
                self._write_truth()

    def _write_truth(self) -> None:
        self._written = self.max_true_force_n
        if not self.truth_path:
            return
        tmp = self.truth_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"max_true_contact_force_n": self.max_true_force_n, "max_true_contact_bodies": self._bodies}, f)
        os.replace(tmp, self.truth_path)

    def serve(self, stop=lambda: False) -> None:
        """Run the 1 kHz loop at real time until stop() is true."""
        try:
            while not stop():
                self.server.run_once(True)
        finally:
            self._write_truth()
            self.server.cleanup()
            self.sim.cleanup()
