"""Frozen, validated configuration. Every parameter the paper leaves open is chosen here, with
the reason next to it. A run's effective configuration is `CalibrationConfig.to_dict()`.

Units: metres, radians, seconds."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

__all__ = [
    "ActionConfig",
    "CalibrationConfig",
    "ConfigError",
    "CONTACT_SOURCES",
    "ContactConfig",
    "FrankaConfig",
    "QualityConfig",
    "RefineConfig",
    "ValidationConfig",
    "ROBOT_PRESETS",
    "ConvergenceConfig",
    "FilterConfig",
    "MujocoConfig",
    "RobotConfig",
    "SdfConfig",
    "SimConfig",
    "load_config",
]


class ConfigError(ValueError):
    """A configuration value is out of range or of the wrong type; the message quotes it."""


def _check(cond: bool, name: str, value: Any, expected: str) -> None:
    if not cond:
        raise ConfigError(f"{name} = {value!r}: expected {expected}")


def _positive(obj, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"{type(obj).section}.{n}", v,
               "a finite number > 0")


@dataclass(frozen=True)
class RobotConfig:
    section = "robot"
    # a path; empty: the Franka Panda of example-robot-data; "fr3": the built-in FR3; "ur5": the
    # UR5 with its gripper, "xarm7", "kinova": the xArm 7 and the Kinova Jaco 2 of
    # example-robot-data (robot.EXAMPLE_ROBOTS; ROBOT_PRESETS has the keys that go with each)
    urdf: str = ""
    package_dirs: tuple[str, ...] = ()
    ee_frame: str = "panda_hand"
    ee_links: tuple[str, ...] = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
    # Closed fingers: the URDF's mimic joint is not applied by pinocchio, so both are locked.
    locked_joints: Mapping[str, float] = field(
        default_factory=lambda: MappingProxyType({"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0})
    )
    # a tool on the hand (a probe, an open gripper): a closed mesh file in metres, or "probe"
    # (a 12 cm stylus with a 1 cm ball), placed in ee_frame by ee_mesh_pose (x y z roll pitch
    # yaw, m and rad); it joins ee_links' geometry as the hand (with no ee_links, it is the hand)
    ee_mesh: str = ""
    ee_mesh_pose: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    q_home: tuple[float, ...] = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
    approach_axis_ee: tuple[float, float, float] = (0.0, 0.0, 1.0)  # the fingers point along +z of panda_hand
    ee_points: int = 600  # L
    # m the hand keeps from the arm's own links in every planned posture (robot.SelfCollision)
    self_clearance: float = 0.01
    ee_points_seed: int = 0
    cluster_size: int = 16  # points per bounding-sphere cluster of P^e (kernel culling)

    def __post_init__(self):
        _check(isinstance(self.ee_points, int) and self.ee_points >= 8, "robot.ee_points", self.ee_points,
               "an integer >= 8")
        _check(math.isfinite(self.self_clearance) and 0.0 <= self.self_clearance <= 0.1, "robot.self_clearance",
               self.self_clearance, "0 to 0.1 m")
        _check(isinstance(self.cluster_size, int) and self.cluster_size >= 1, "robot.cluster_size",
               self.cluster_size, "an integer >= 1")
        _check(len(self.ee_mesh_pose) == 6 and all(math.isfinite(float(v)) for v in self.ee_mesh_pose),
               "robot.ee_mesh_pose", self.ee_mesh_pose, "x y z roll pitch yaw (6 finite numbers, m and rad)")
        _check(len(self.approach_axis_ee) == 3 and math.hypot(*self.approach_axis_ee) > 0.5,
               "robot.approach_axis_ee", self.approach_axis_ee, "a unit 3-vector")
        object.__setattr__(self, "locked_joints", MappingProxyType(dict(self.locked_joints)))


@dataclass(frozen=True)
class SdfConfig:
    section = "sdf"
    resolution: float = 0.002  # Delta_sdf (paper: 2 mm)
    margin: float = 0.05  # grid extends this far beyond the object's bounds
    # Values are clamped to +-truncation: still 1-Lipschitz (so the kernel's bounds hold), and
    # a contact 5 cm off already has weight exp(-50) at sigma_P = 5 mm.
    truncation: float = 0.05
    cache_dir: str = ""  # empty: $XDG_CACHE_HOME/selfcal or ~/.cache/selfcal
    exact: bool = False  # distances from the mesh BVH instead of the grid (slow; for comparison)

    def __post_init__(self):
        _positive(self, "resolution", "margin", "truncation")
        # below half a millimetre a grid takes hours to build and gigabytes to hold (the paper
        # sweeps 2 to 20 mm)
        _check(0.0005 <= self.resolution <= 0.05, "sdf.resolution", self.resolution, "0.0005 to 0.05 m")


@dataclass(frozen=True)
class FilterConfig:
    section = "filter"
    particles: int = 100_000  # M
    sigma_p: float = 0.005  # sigma_P of the contact likelihood, a standard deviation (m)
    delta_p: float = 0.003  # penetration depth that rejects a particle on a no-contact event (m)
    epsilon: float = 1e-6  # weight factor of such a rejection
    # Motion-model noise at t=1; the verifier scales it by alpha/beta afterwards (Eq. sigma_t).
    # Small: directions an action does not observe random-walk by this much per action.
    sigma_trans0: float = 0.002
    sigma_rot0: float = 0.002
    sigma_scale_min: float = 0.05  # sigma_t never drops below 5% of sigma_0 (keeps particles diverse)
    sigma_scale_max: float = 4.0
    # A contact event whose lower bound on d exceeds this gets its bound's likelihood instead of
    # the exact one: weight <= exp(-far^2/(2 sigma_P^2)) = e^-32 at 4 cm, i.e. already dead.
    far_contact: float = 0.04
    cull: bool = True  # bounding-sphere culling in the kernel (exact except the far-contact bound)
    # Progressive correction: an action's likelihood is applied in stages that each keep at least
    # this fraction of M effective particles (0: in one step, as in the paper). Without it the
    # first informative touches collapse 100k particles onto a few hundred, often in a wrong mode.
    min_ess_fraction: float = 0.05
    max_stages: int = 8
    threads: int = 0  # CPU worker threads for the kernel launch; 0 = all cores

    def __post_init__(self):
        _check(isinstance(self.particles, int) and self.particles >= 10, "filter.particles", self.particles,
               "an integer >= 10")
        _positive(self, "sigma_p", "delta_p", "epsilon", "sigma_trans0", "sigma_rot0", "sigma_scale_min",
                  "sigma_scale_max", "far_contact")
        _check(self.epsilon < 1, "filter.epsilon", self.epsilon, "< 1")
        _check(self.sigma_scale_min <= 1 <= self.sigma_scale_max, "filter.sigma_scale_min/max",
               (self.sigma_scale_min, self.sigma_scale_max), "min <= 1 <= max")
        _check(isinstance(self.threads, int) and self.threads >= 0, "filter.threads", self.threads, "an integer >= 0")
        _check(0.0 <= self.min_ess_fraction < 1.0, "filter.min_ess_fraction", self.min_ess_fraction, "in [0, 1)")
        _check(isinstance(self.max_stages, int) and self.max_stages >= 1, "filter.max_stages", self.max_stages,
               "an integer >= 1")


@dataclass(frozen=True)
class ConvergenceConfig:
    """Section VI. Thresholds are standard deviations (the paper's variance thresholds squared)."""

    section = "convergence"
    # theta_V: particles agree to 5 mm / 10 mrad (1 std) -- what contacts of a 5 mm sigma_P on
    # a 2 mm SDF support; rotation about the normals of flat faces is the loosest direction.
    theta_std_trans: float = 0.005
    theta_std_rot: float = 0.01
    window: int = 3  # h
    eps_mean_trans: float = 0.002  # epsilon_M: the estimate moved < 2 mm over the window
    eps_mean_rot: float = 0.003
    eps_std_trans: float = 0.002  # epsilon_V: the spread changed < 2 mm over the window
    eps_std_rot: float = 0.003
    # how S reads ran_V. "range": the paper's, max - min of the spread over the window. "growth":
    # only how far the spread grew (latest - least), so a touch that narrows the particles does
    # not count as instability (under "range" each informative touch after C restarts the five
    # consecutive iterations: benchmarks/DECISIONS.md); a spread that widens still fails S.
    spread_stability: str = "growth"
    delta_e: float = 0.005  # delta_E: one sigma_P of disagreement with an observation is tolerated
    # V checks the estimate against the events of this many latest actions (0: all so far). The
    # paper checks Z_t alone (1), which a wrong pose that fits the last face passes; over all of
    # them the mean of a still spread posterior rarely passes, and sigma never shrinks.
    consistency_actions: int = 3
    alpha: float = 1.5  # sigma grows when confident but inconsistent
    beta: float = 0.7  # and shrinks when stable and consistent
    consecutive: int = 5  # the paper's 5 iterations of C and S and V
    # what C and S read. "particles": the paper's, the particles' spread and mean. "information":
    # the estimate refined on every contact so far (selfcal_core.refine) and the 1-sigma of the
    # contacts' information there (plus a stored prior's), the refined pose then what the run acts
    # on, checks and reports. The particles' spread is wider than the contacts support (the
    # motion noise's walk), and reaches the thresholds actions later (benchmarks/ACCURACY.md)
    confidence: str = "information"

    def __post_init__(self):
        _positive(self, "theta_std_trans", "theta_std_rot", "eps_mean_trans", "eps_mean_rot", "eps_std_trans",
                  "eps_std_rot", "delta_e")
        _check(isinstance(self.window, int) and self.window >= 1, "convergence.window", self.window, "an integer >= 1")
        _check(isinstance(self.consecutive, int) and self.consecutive >= 1, "convergence.consecutive",
               self.consecutive, "an integer >= 1")
        _check(self.alpha > 1, "convergence.alpha", self.alpha, "> 1")
        _check(isinstance(self.consistency_actions, int) and self.consistency_actions >= 0,
               "convergence.consistency_actions", self.consistency_actions, "an integer >= 0")
        _check(0 < self.beta < 1, "convergence.beta", self.beta, "in (0, 1)")
        _check(self.spread_stability in ("range", "growth"), "convergence.spread_stability", self.spread_stability,
               '"range" (the paper\'s) or "growth"')
        _check(self.confidence in ("particles", "information"), "convergence.confidence", self.confidence,
               '"particles" (the paper\'s) or "information"')


@dataclass(frozen=True)
class ActionConfig:
    section = "actions"
    candidates: int = 1000  # D, over all segments
    # "sparsity": the paper's rule (random segment, the normal least like those touched before).
    # "uncertainty": the candidate whose slide is expected to shrink the estimate's variances most,
    # each in units of its convergence threshold theta_V (a Kalman update, linearized about the
    # estimate, of the events along the slide), so that touches go where the estimate is weakest.
    strategy: str = "uncertainty"
    # "uncertainty": of the first this many feasible candidates (best score first), the one whose
    # score per second of its planned robot time is highest, so that a touch near the arm beats a
    # slightly better one behind a long slow way; 1: the best feasible one. Not the default yet: 4
    # led a demo to a start under the table top, whose way home then met it at 60 N, and the runs
    # that measured 4 predate the slower way home of the fix (benchmarks/ACCURACY.md)
    rate_among: int = 1
    switch_prob: float = 0.1  # "sparsity": chance of moving to another segment after an infeasible candidate
    standoff: float = 0.12  # approach starts this far from r along n (m)
    overshoot: float = 0.20  # and may go this far past r before it counts as a miss
    max_slide: float = 0.08  # maximum sliding distance (m)
    event_spacing: float = 0.01  # one contact event per 1 cm of travel (Sec. V-A)
    clearance: float = 0.01  # the start pose must be this far from the estimated object
    # the transit goes at the driver's near speed where the arm comes closer to the estimated
    # object than this plus three times the estimate's uncertainty (an impact at full speed is ~80 N)
    slow_clearance: float = 0.05  # m
    floor_height: float = 0.0  # z of the floor in the world frame: no candidates on or under it
    # the robot's own base and shoulder, which the hand must keep out of: a column of this radius
    # about the base's z axis, up to this height above the base. On franky-sim the FR3's hand hit
    # its own base at 0.15 m and its folded arm at 0.17 m (benchmarks/RESULTS.md); joint torques
    # read either as a touch of the object
    base_keepout_radius: float = 0.25  # m
    base_keepout_height: float = 0.45  # m
    coacd_threshold: float = 0.08  # CoACD concavity threshold
    coacd_max_parts: int = 16
    seed_offset: int = 17

    def __post_init__(self):
        _positive(self, "standoff", "overshoot", "max_slide", "event_spacing", "clearance", "coacd_threshold",
                  "base_keepout_radius", "base_keepout_height")
        _check(self.slow_clearance >= 0, "actions.slow_clearance", self.slow_clearance, ">= 0 m")
        _check(isinstance(self.candidates, int) and self.candidates >= 1, "actions.candidates", self.candidates,
               "an integer >= 1")
        _check(isinstance(self.rate_among, int) and self.rate_among >= 1, "actions.rate_among", self.rate_among,
               "an integer >= 1")
        _check(0 <= self.switch_prob <= 1, "actions.switch_prob", self.switch_prob, "in [0, 1]")
        _check(self.strategy in ("sparsity", "uncertainty"), "actions.strategy", self.strategy,
               "'sparsity' or 'uncertainty'")


@dataclass(frozen=True)
class SimConfig:
    """The kinematic touch simulator (ground truth lives here only)."""

    section = "sim"
    contact_tol: float = 0.0005  # the hand touches when the exact gap is below 0.5 mm
    press_depth: float = 0.01  # while sliding, the hand follows the surface down at most this far
    encoder_noise: float = 0.0  # std of joint-angle noise added to reported q (rad)
    ee_sample_points: int = 4000  # dense sample of the hand for exact hand-mesh distances

    def __post_init__(self):
        _positive(self, "contact_tol", "press_depth")
        _check(self.encoder_noise >= 0, "sim.encoder_noise", self.encoder_noise, ">= 0")


@dataclass(frozen=True)
class ContactConfig:
    """The contact detector: raw wrist wrench or joint torques -> contact state -> Z_t (Section
    V-A)."""

    section = "contact"
    # where the external force comes from: "wrench", a wrist force/torque sensor; "joint_torque",
    # the measured joint torques minus the arm's model (gravity, Coriolis) mapped to the hand
    # through the Jacobian; "external_torque", the robot's own estimate of the external joint
    # torques (a Franka's tau_ext_hat_filtered, from its identified model at 1 kHz) mapped the
    # same way. A Franka has no wrist sensor: one of the last two
    source: str = "wrench"
    # external force magnitude that starts a contact, and the lower one that ends it (hysteresis)
    on_threshold: float = 3.0  # N
    off_threshold: float = 1.5  # N
    # in the free-space moves between actions the hand's own inertia loads the sensor by up to
    # ~3 N at 0.25 m/s (measured); a collision there is fast and hard, so a higher threshold
    transit_threshold: float = 8.0  # N
    # the raw state must persist this long before the detected one follows (debouncing)
    debounce_on: float = 0.008  # s
    debounce_off: float = 0.03  # s
    # first-order low-pass on the wrench: contact chatter at ~90 Hz averages out
    lowpass_tau: float = 0.03  # s
    tare_time: float = 0.1  # s of free-space samples averaged into the per-action bias
    miss_window: float = 0.10  # a miss reports no-contact events over this last stretch of the approach (m)
    # hard limit on the external force: the driver aborts the action above it (the detector
    # counts it as a contact at once, without debouncing)
    force_limit: float = 30.0  # N
    # known payload below the sensor (hand + fingers); empty: from the URDF's inertials
    payload_mass: float = -1.0  # kg, < 0: from the URDF
    payload_com_ee: tuple[float, ...] = ()  # m, in the ee frame
    gravity_base: tuple[float, float, float] = (0.0, 0.0, -9.81)  # m/s^2, the base mounted upright
    # the joint-torque source's thresholds, in place of the three above: its estimate carries the
    # model's errors, the torque sensors' offsets and, while moving, the arm's own inertia
    torque_on_threshold: float = 4.0  # N
    torque_off_threshold: float = 1.0  # N
    torque_transit_threshold: float = 15.0  # N

    def __post_init__(self):
        _check(self.source in CONTACT_SOURCES, "contact.source", self.source, f"one of {', '.join(CONTACT_SOURCES)}")
        _positive(self, "on_threshold", "off_threshold", "transit_threshold", "lowpass_tau", "tare_time",
                  "miss_window", "force_limit", "torque_on_threshold", "torque_off_threshold",
                  "torque_transit_threshold")
        for prefix in ("", "torque_"):
            on, transit = getattr(self, prefix + "on_threshold"), getattr(self, prefix + "transit_threshold")
            _check(self.force_limit > max(on, transit), "contact.force_limit", self.force_limit,
                   f"> contact.{prefix}on_threshold and contact.{prefix}transit_threshold")
            off = getattr(self, prefix + "off_threshold")
            _check(off < on, f"contact.{prefix}off_threshold", off, f"< contact.{prefix}on_threshold ({on})")
        for n in ("debounce_on", "debounce_off"):
            _check(getattr(self, n) >= 0, f"contact.{n}", getattr(self, n), ">= 0 s")
        _check(len(self.payload_com_ee) in (0, 3), "contact.payload_com_ee", self.payload_com_ee,
               "empty or 3 numbers (m)")
        _check(len(self.gravity_base) == 3, "contact.gravity_base", self.gravity_base, "3 numbers (m/s^2)")

    def thresholds(self) -> tuple[float, float, float]:
        """(on, off, transit) in N for the configured source."""
        if self.source in TORQUE_SOURCES:
            return self.torque_on_threshold, self.torque_off_threshold, self.torque_transit_threshold
        return self.on_threshold, self.off_threshold, self.transit_threshold


CONTACT_SOURCES = ("wrench", "joint_torque", "external_torque")
TORQUE_SOURCES = ("joint_torque", "external_torque")  # the joint-torque thresholds (torque_*) apply


@dataclass(frozen=True)
class MujocoConfig:
    """The MuJoCo physics driver. Solver settings were chosen for stable sliding contact (see
    selfcal_core/mujoco_sim.py): the default solref chatters at friction 0.5."""

    section = "mujoco"
    timestep: float = 0.001  # s; the controller and the sensor stream run at this rate too
    friction: float = 0.3  # sliding friction between the hand and the object
    solref_timeconst: float = 0.04  # s, contact stiffness: softer chatters less, penetrates more
    impratio: float = 1.0
    joint_damping: float = 1.0  # N m s/rad (the URDF's 0.003 is unrealistically low)
    joint_armature: float = 0.1  # kg m^2, reflected rotor inertia
    # Cartesian impedance tau = J^T (K e - D xdot) + bias + nullspace posture
    stiffness_trans: float = 1500.0  # N/m
    stiffness_rot: float = 80.0  # N m/rad
    damping_ratio: float = 1.0
    nullspace_stiffness: float = 10.0  # N m/rad towards the planned joint posture
    # joint impedance for free-space moves (Franka's joint impedance example gains)
    joint_stiffness: tuple[float, ...] = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)  # N m/rad
    # m/s in free space. A joint move's speeds bound its fastest point, the arm's links and hand
    # alike, from rest to rest (skill.rest_to_rest)
    transit_speed: float = 0.25
    # m/s where the transit comes near the estimated object (actions.slow_clearance), where an
    # error of the estimate makes its collisions: the hand hitting a face at 0.05 m/s peaked at
    # 32.6 N (true contact force; the wrist read 30.8 N and aborted)
    near_speed: float = 0.03
    approach_speed: float = 0.02  # m/s along -n: a 5 cm/s impact peaks near 30 N
    # m/s: at 2 cm/s four MuJoCo table seeds made as many contacts an action and as small an error
    # as at 1 cm/s (benchmarks/ACCURACY.md)
    slide_speed: float = 0.02
    # m/s along a slide's last stretch where the estimate's uncertainty may put something beside
    # the face in the hand's way (SlideCommand.slow_slide): sliding across the workcell's box
    # where it was not planned, the UR5's gripper chattered up to 23.1 N true at 2 cm/s, 11.8 N
    # at 1 cm/s (benchmarks/ACCURACY.md)
    slide_near_speed: float = 0.01
    press_force: float = 4.0  # N along -n while sliding
    # 1/s: the slide's press follows the measured force back to press_force (0: the feed-forward
    # alone). A Franka's impedance presses through a spring whose target is off by the kinematic
    # models' disagreement (up to franka.model_tolerance, 2 mm: 3 N at 1500 N/m)
    press_gain: float = 2.0
    # a slide that pushes the hand against something (a wall, a step) ends there: its events are
    # good, and pushing on would only reach the force limit. Measured (30 ms low-pass): a free
    # slide peaks at ~7.5 N; the unfiltered force there reaches 12.5 N
    slide_stop_force: float = 12.0  # N
    # rad: the approach or slide ends where a joint comes this close to its limit. Pressed against
    # its stop, a joint takes a torque its sensor cannot tell from a touch (MuJoCo table, joint-
    # torque source: 4-7 cm false touches with joint 2 at its limit); a Franka would reflex there
    joint_limit_stop: float = 0.02
    # the simulated robot's own collision reflex (a real arm's joint-torque collision detection):
    # contact force on the arm's links, where the wrist sensor cannot see it, aborts the action
    arm_collision_force: float = 20.0  # N
    wrench_noise_force: float = 0.3  # N, std of white noise on the F/T force
    wrench_noise_torque: float = 0.02  # N m
    encoder_noise: float = 1e-5  # rad, std on reported joint angles
    torque_noise: float = 0.05  # N m, std on reported joint torques
    # std of a constant offset per joint torque sensor, drawn once per run (N m): the tare of the
    # joint-torque contact source must remove it, at the posture where it tares
    torque_bias: float = 0.3
    # s of simulated time per action (to the end of the slide) before it is aborted: an early,
    # uncertain action goes slowly most of the way (~40 s)
    max_action_time: float = 120.0
    # after a touch or a miss the arm waits at the action's start for the next command this long
    # (s of wall time), which may go straight from there (SlideCommand.hop_from); then, or when a
    # command comes that does not, or when the driver closes, it goes home. 0: home at once
    park_timeout: float = 30.0
    render_width: int = 640
    render_height: int = 480

    def __post_init__(self):
        _positive(self, "timestep", "solref_timeconst", "impratio", "stiffness_trans", "stiffness_rot",
                  "damping_ratio", "transit_speed", "near_speed", "approach_speed", "slide_speed", "slide_near_speed",
                  "press_force", "slide_stop_force", "joint_limit_stop", "arm_collision_force", "max_action_time")
        _check(self.timestep <= 0.005, "mujoco.timestep", self.timestep, "<= 0.005 s for stable contact")
        _check(self.solref_timeconst >= 2 * self.timestep, "mujoco.solref_timeconst", self.solref_timeconst,
               f">= 2 x mujoco.timestep ({2 * self.timestep})")
        _check(self.park_timeout >= 0, "mujoco.park_timeout", self.park_timeout, ">= 0 s")
        _check(self.slide_near_speed <= self.slide_speed, "mujoco.slide_near_speed", self.slide_near_speed,
               f"<= mujoco.slide_speed ({self.slide_speed}) m/s")
        for n in ("friction", "joint_damping", "joint_armature", "nullspace_stiffness", "wrench_noise_force",
                  "wrench_noise_torque", "encoder_noise", "torque_noise", "torque_bias", "press_gain"):
            _check(getattr(self, n) >= 0, f"mujoco.{n}", getattr(self, n), ">= 0")
        _check(len(self.joint_stiffness) >= 1 and all(k > 0 for k in self.joint_stiffness), "mujoco.joint_stiffness",
               self.joint_stiffness, "positive numbers, one per arm joint (N m/rad)")


@dataclass(frozen=True)
class FrankaConfig:
    """The Franka driver (franky over libfranka): the touch-and-slide skill's motions and gains
    are [mujoco]'s (one skill); these are the real arm's own settings."""

    section = "franka"
    period: float = 0.005  # s between two targets streamed to the robot's impedance controllers
    # libfranka's realtime check: "enforce" (a PREEMPT_RT kernel, as Franka requires), "ignore",
    # or "auto": enforce unless the robot address is a loopback one (a simulator on this machine)
    realtime: str = "auto"
    # the robot's own collision reflex (set_collision_behavior): joint torques (N m) and the
    # Cartesian wrench (N, N m) above which it stops by itself; above the driver's force limit,
    # which acts first
    collision_torques: tuple[float, ...] = (25.0, 25.0, 22.0, 20.0, 15.0, 12.5, 10.0)
    collision_forces: tuple[float, ...] = (40.0, 40.0, 40.0, 30.0, 30.0, 30.0)
    # franky's relative dynamics factor of the joint moves to and from the start pose
    dynamics_factor: float = 0.1
    # no motion of the skill may be faster than this (m/s of the hand): checked at start-up
    max_speed: float = 0.25
    # the robot's kinematics must agree with robot.urdf's this well (m), or the wrong model is in use
    model_tolerance: float = 0.002

    def __post_init__(self):
        _positive(self, "period", "dynamics_factor", "max_speed", "model_tolerance")
        _check(self.period <= 0.05, "franka.period", self.period, "<= 0.05 s")
        _check(self.realtime in ("auto", "enforce", "ignore"), "franka.realtime", self.realtime,
               "'auto', 'enforce' or 'ignore'")
        _check(self.dynamics_factor <= 1.0, "franka.dynamics_factor", self.dynamics_factor, "<= 1")
        _check(len(self.collision_torques) == 7 and all(v > 0 for v in self.collision_torques),
               "franka.collision_torques", self.collision_torques, "7 positive numbers (N m)")
        _check(len(self.collision_forces) == 6 and all(v > 0 for v in self.collision_forces),
               "franka.collision_forces", self.collision_forces, "6 positive numbers (N, N m)")


@dataclass(frozen=True)
class QualityConfig:
    """When a result is flagged as not to be trusted (selfcal_core.quality)."""

    section = "quality"
    # the contacts' signed distances to the exact mesh at the estimate: an RMS above this (m)
    # says the estimate does not explain the touches
    residual_rms_max: float = 0.004
    # a direction of the pose constrained this many times more weakly (in standard deviation)
    # than the best one is "insufficient excitation"
    max_weakness: float = 20.0

    def __post_init__(self):
        _positive(self, "residual_rms_max")
        _check(self.max_weakness > 1.0, "quality.max_weakness", self.max_weakness, "> 1")


@dataclass(frozen=True)
class RefineConfig:
    """The least-squares refinement of the filter's estimate on the exact mesh (selfcal_core.refine)."""

    section = "refine"
    # on: under MuJoCo it lowered the error and each object's worst case on all five objects
    # (39 runs: the table 0.16 -> 0.07 cm; benchmarks/ACCURACY.md)
    enabled: bool = True
    # m: the Cauchy loss's scale; a residual far beyond it hardly pulls (a contact the detector got wrong)
    loss_scale: float = 0.002
    # a no-contact event may sit this deep in the mesh before it counts (the filter's delta_p)
    free_penetration: float = 0.003
    max_shift_trans: float = 0.02  # m, per axis: a refinement, not a new search
    max_shift_rot: float = 0.04  # rad
    max_iterations: int = 50

    def __post_init__(self):
        _check(isinstance(self.enabled, bool), "refine.enabled", self.enabled, "true or false")
        _positive(self, "loss_scale", "max_shift_trans", "max_shift_rot")
        _check(self.free_penetration >= 0, "refine.free_penetration", self.free_penetration, ">= 0 m")
        _check(isinstance(self.max_iterations, int) and self.max_iterations >= 1, "refine.max_iterations",
               self.max_iterations, "an integer >= 1")


@dataclass(frozen=True)
class ValidationConfig:
    """Touches that check an estimate and never enter it (selfcal_core.validate, `selfcal verify`)."""

    section = "validation"
    touches: int = 3
    # a touch passes when the hand meets the surface within this (m) of where the estimate puts it
    tolerance: float = 0.004
    # checks go at least this far (m) from the places touched before, and from each other
    min_distance: float = 0.05
    # C, S and V held this many times in a row, the touches check the estimate and decide the stop:
    # passing, the run ends; at the first failed touch it goes on, and checks again after as many in
    # a row. 0: the run stops by convergence.consecutive alone (the paper's), the touches only report.
    check_after: int = 1

    def __post_init__(self):
        _check(isinstance(self.touches, int) and self.touches >= 0, "validation.touches", self.touches,
               "an integer >= 0")
        _check(isinstance(self.check_after, int) and self.check_after >= 0, "validation.check_after",
               self.check_after, "an integer >= 0")
        _positive(self, "tolerance")
        _check(self.min_distance >= 0, "validation.min_distance", self.min_distance, ">= 0 m")


# --robot NAME: the robot.* keys of a built-in arm (the URDF's name is resolved by RobotModel.load)
ROBOT_PRESETS = {
    "panda": {"robot.urdf": "", "robot.ee_frame": "panda_hand",
              "robot.ee_links": ["panda_hand", "panda_leftfinger", "panda_rightfinger"],
              "robot.locked_joints": {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}},
    "fr3": {"robot.urdf": "fr3", "robot.ee_frame": "fr3_hand",
            "robot.ee_links": ["fr3_hand", "fr3_leftfinger", "fr3_rightfinger"],
            "robot.locked_joints": {"fr3_finger_joint1": 0.0, "fr3_finger_joint2": 0.0}},
    # the gripper is rigid boxes on tool0 (fingers along tool0's z, wrist_3_link's y), and the
    # wrist's last link moves with it a few centimetres behind: the hand is both, felt by a
    # sensor at wrist_3_link (a flange sensor on tool0 would leave that link to the arm, and the
    # planner then finds no touch where it stays clear). At home tool0 points down at (0.35, 0.15,
    # 0.45) m, the finger tips 6 cm below it. Simulated joint gains follow its effort limits
    # (150 N m shoulder and elbow, 28 N m wrists).
    "ur5": {"robot.urdf": "ur5", "robot.ee_frame": "wrist_3_link",
            "robot.ee_links": ["wrist_3_link", "ee_link", "tool0"], "robot.approach_axis_ee": [0.0, 1.0, 0.0],
            "robot.locked_joints": {}, "robot.q_home": [0.114, -1.858, 1.767, -1.48, -1.571, -1.457],
            "mujoco.joint_stiffness": [600.0, 600.0, 600.0, 150.0, 150.0, 100.0]},
    # the xArm 7 with the built-in probe on its flange (link_eef), which leads along +z; at home it
    # points down at (0.35, 0.15, 0.45) m. The probe alone is the hand: the wrist sensor on the
    # flange does not feel link7, an arm link. Gains follow its effort limits (50 N m to 20 N m).
    "xarm7": {"robot.urdf": "xarm7", "robot.ee_frame": "link_eef", "robot.ee_links": [],
              "robot.locked_joints": {}, "robot.ee_mesh": "probe",
              "robot.q_home": [0.401, -0.27, 0.003, 1.408, 0.001, 1.678, 0.404],
              "mujoco.joint_stiffness": [400.0, 400.0, 300.0, 300.0, 150.0, 100.0, 50.0]},
    # the Kinova Jaco 2 (j2s6s200) with its two fingers open (fixed joints in its URDF): the hand
    # is link_6 (the wrist's housing and the fingers' base) and the fingers, leading along -z of
    # link_6; at home they point down at (0.35, 0.15, 0.45) m. Gains follow its effort limits
    # (80 N m at the shoulder, 20 N m at the wrists).
    "kinova": {"robot.urdf": "kinova", "robot.ee_frame": "j2s6s200_link_6",
               "robot.ee_links": ["j2s6s200_link_6", "j2s6s200_link_finger_1", "j2s6s200_link_finger_tip_1",
                                  "j2s6s200_link_finger_2", "j2s6s200_link_finger_tip_2"],
               "robot.locked_joints": {}, "robot.approach_axis_ee": [0.0, 0.0, -1.0],
               "robot.q_home": [1.146, 2.968, 4.42, 3.142, 4.831, 1.146],
               "mujoco.joint_stiffness": [300.0, 500.0, 300.0, 150.0, 150.0, 100.0]},
}


@dataclass(frozen=True)
class CalibrationConfig:
    robot: RobotConfig = field(default_factory=RobotConfig)
    sdf: SdfConfig = field(default_factory=SdfConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    convergence: ConvergenceConfig = field(default_factory=ConvergenceConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    mujoco: MujocoConfig = field(default_factory=MujocoConfig)
    franka: FrankaConfig = field(default_factory=FrankaConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    max_actions: int = 60  # the run stops after this many actions, converged or not (exit 3)
    initial_error_trans: float = 0.15  # half-width of U(+-e) per axis (paper: 15 cm)
    initial_error_rot: float = 0.15  # (paper: 0.15 rad)
    # `--prior result.json`: a stored calibration's covariance of the 6-vector (36 numbers,
    # row-major; m and rad), already inflated (calibrate.prior_from_result); the particles start
    # from N(X_0, it) instead of the initial_error box. Empty: the box.
    prior_covariance: tuple[float, ...] = ()
    # how a stored covariance is inflated: its 1-sigma times prior_inflation, plus a floor for an
    # object moved since (the re-calibration after a bump is what a prior is for)
    prior_inflation: float = 3.0
    prior_min_std_trans: float = 0.02  # m
    prior_min_std_rot: float = 0.03  # rad
    device: str = "auto"  # "cpu", "cuda", "cuda:N" or "auto"

    def __post_init__(self):
        _check(isinstance(self.max_actions, int) and self.max_actions >= 1, "max_actions", self.max_actions,
               "an integer >= 1")
        # a prior wider than a metre or half a turn is not a guess of where the robot stands
        for n, most in (("initial_error_trans", 1.0), ("initial_error_rot", math.pi)):
            v = getattr(self, n)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= most, n, v,
                   f"a number from 0 to {most:.4g} ({'m' if n.endswith('trans') else 'rad'})")
        if self.prior_covariance:
            P = np.asarray(self.prior_covariance, dtype=np.float64)
            ok = P.size == 36 and bool(np.all(np.isfinite(P)))
            if ok:
                P = P.reshape(6, 6)
                ok = np.allclose(P, P.T, rtol=1e-9, atol=1e-15) and np.linalg.eigvalsh(P)[0] > 0
            _check(ok, "prior_covariance", self.prior_covariance,
                   "36 numbers: a symmetric positive definite 6x6 covariance (m^2, rad^2), or none")
        for n in ("prior_inflation", "prior_min_std_trans", "prior_min_std_rot"):
            v = getattr(self, n)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, n, v, "a positive number")
        _check(self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"), "device",
               self.device, "'auto', 'cpu', 'cuda' or 'cuda:N'")
        off = self.contact.thresholds()[1]
        _check(off < self.mujoco.press_force < self.contact.force_limit, "mujoco.press_force",
               self.mujoco.press_force,
               f"between the {self.contact.source} source's off threshold ({off}) and contact.force_limit "
               f"({self.contact.force_limit}) N, or sliding would lose contact or abort")
        _check(self.mujoco.press_force < self.mujoco.slide_stop_force < self.contact.force_limit,
               "mujoco.slide_stop_force", self.mujoco.slide_stop_force,
               f"between mujoco.press_force ({self.mujoco.press_force}) and contact.force_limit "
               f"({self.contact.force_limit}) N")

    def to_dict(self) -> dict:
        """Plain nested dict (lists for tuples): the run's effective parameters, TOML/JSON-ready."""

        def conv(v):
            if dataclasses.is_dataclass(v):
                return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
            if isinstance(v, Mapping):
                return {k: conv(x) for k, x in v.items()}
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            return v

        return conv(self)

    def replace(self, **overrides) -> "CalibrationConfig":
        """Copy with dotted-key overrides, e.g. replace(**{"filter.particles": 2000})."""
        return from_dict(_merge(self.to_dict(), overrides))


def _merge(base: dict, dotted: Mapping[str, Any]) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for key, value in dotted.items():
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown configuration key {key!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"unknown configuration key {key!r}")
        node[parts[-1]] = value
    return out


_KINDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string", tuple: "a list"}


def _build(cls, values: Mapping[str, Any], where: str):
    defaults = cls()
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in values.items():
        if k not in known:
            raise ConfigError(f"unknown configuration key '{where}{k}' (known: {', '.join(sorted(known))})")
        default = getattr(defaults, k)
        if dataclasses.is_dataclass(default):
            if not isinstance(v, Mapping):
                raise ConfigError(f"[{k}] must be a table, got {v!r}")
            v = _build(type(default), v, f"{k}.")
        elif isinstance(default, Mapping):
            if not isinstance(v, Mapping):
                raise ConfigError(f"{where}{k} = {v!r}: expected a table")
        else:
            if isinstance(default, tuple) and isinstance(v, list):
                v = tuple(v)
            if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if type(v) is not type(default):
                raise ConfigError(f"{where}{k} = {v!r}: expected {_KINDS.get(type(default), type(default).__name__)}")
        kwargs[k] = v
    return cls(**kwargs)


def from_dict(values: Mapping[str, Any]) -> CalibrationConfig:
    """CalibrationConfig from nested dicts as read from TOML; unknown keys are refused."""
    return _build(CalibrationConfig, values, "")


def load_config(path: str | None = None, overrides: Mapping[str, Any] | None = None) -> CalibrationConfig:
    """Read a TOML file (sections [robot], [sdf], [filter], [convergence], [actions], [sim] and
    top-level keys), then apply dotted-key overrides. Errors name the file and the key."""
    values: dict = {}
    if path:
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib
        try:
            with open(path, "rb") as f:
                values = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file {path!r} does not exist") from None
        except IsADirectoryError:
            raise ConfigError(f"config file {path!r} is a directory: expected a TOML file") from None
        except OSError as exc:
            raise ConfigError(f"config file {path!r} cannot be read: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"config file {path!r} is not text: expected a TOML file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path!r} is not valid TOML: {exc}") from None
    try:
        cfg = from_dict(values)
        return cfg.replace(**overrides) if overrides else cfg
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path else str(exc)) from None
