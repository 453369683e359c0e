"""Alg. 1's iteration, once: plan a slide from the estimate, execute it on a driver, update the
particle filter with sigma_t from the previous verdict, verify, record, stop by the criteria.

The roles are pure handlers over their own state -- `Estimator`, `Verifier`, `Planner` and the
planner's `RunControl` (the next command, when and why the run stops) -- and `EstimationLoop`
chains the estimator and the verifier. `run_calibration` (one process), the Zenoh services
(each its role), replay and the sweep bench run these same objects, so they cannot drift apart."""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import se3
from .actions import (SPREAD_SIGMAS, ActionSelector, Candidates, check_places, command_route, command_start,
                      hop_joint_path, hop_via, least_clearance, make_candidates, plan_slide,
                      slide_slow_stretch, slow_stretch, spread_poses, transit_joint_path, travel_time)
from .config import CalibrationConfig, ValidationConfig
from .convergence import ConvergenceMonitor
from .environment import Environment, SdfGrid, build_sdf
from .particle_filter import FilterModel, ParticleFilter, StepResult, resolve_device
from .quality import FALSE_CONTACT_M, Assessment, assess, information_matrix, observability, residuals
from .refine import refine_pose
from .resources import check_memory
from .robot import RobotModel
from .types import (TRANSIT_BACKOFF, ActionEvents, ActionRecord, ContactEvents, Outcome, OutcomeKind, SlideCommand,
                    Verdict)
from .validate import Check, Validation, check_error, first_contact

__all__ = [
    "STOP_CONVERGED",
    "STOP_MAX_ACTIONS",
    "Choice",
    "EstimationLoop",
    "Estimator",
    "Planner",
    "RunControl",
    "Setup",
    "StopRule",
    "Update",
    "Verifier",
    "assess_run",
    "event_poses",
    "make_record",
    "make_result",
    "pose_errors",
    "prepare",
    "prior_from_result",
    "reach_radius",
    "reach_sphere",
    "run_calibration",
    "run_validation",
    "sdf_region",
    "with_prior",
]

STOP_CONVERGED = "converged"  # the stop rule held (and the checks, when they decide, passed)
STOP_MAX_ACTIONS = "max_actions"  # the configured number of actions ran out

log = logging.getLogger(__name__)


@dataclass
class Setup:
    """Everything fixed for a run: environment, robot, SDF, candidates, uploaded filter data.
    robot and candidates are None for an estimation alone from events' Gamma(q_j) already
    computed (`estimation_only`: the sweep over a pack, where there is no robot model)."""

    config: CalibrationConfig
    env: Environment
    robot: RobotModel | None
    sdf: SdfGrid | None
    candidates: Candidates | None
    model: FilterModel
    device: str
    reach: float  # how far the hand's tip gets from the base origin (m)

    @classmethod
    def estimation_only(cls, config: CalibrationConfig, env: Environment, sdf: SdfGrid | None, model: FilterModel,
                        device: str, reach: float) -> "Setup":
        return cls(config, env, None, sdf, None, model, device, reach)


def _random_tips(robot: RobotModel, samples: int, seed: int) -> np.ndarray:
    """(samples, 3) the hand's tip over uniform random joint angles, base frame (m)."""
    rng = np.random.default_rng(seed)
    T = robot.fk(rng.uniform(robot.q_lower, robot.q_upper, size=(samples, robot.nq)))
    return se3.transform_points(T, robot.tip_ee)


def reach_radius(robot: RobotModel, samples: int = 3000, seed: int = 0) -> float:
    """How far from the base origin the hand's tip gets over random joint angles (m)."""
    return float(np.max(np.linalg.norm(_random_tips(robot, samples, seed), axis=1)))


def reach_sphere(robot: RobotModel, samples: int = 3000, seed: int = 0) -> tuple[np.ndarray, float]:
    """(centre (3,), radius m), base frame: the smallest sphere centred on the base's z axis
    that holds the hand's tip over random joint angles -- about the shoulder, so a tighter
    bound of what is in reach than reach_radius's sphere about the base origin."""
    tips = _random_tips(robot, samples, seed)
    heights = np.linspace(tips[:, 2].min(), tips[:, 2].max(), 200)
    radii = np.sqrt(np.sum(tips[:, :2] ** 2, axis=1)[None] + (tips[None, :, 2] - heights[:, None]) ** 2).max(axis=1)
    k = int(np.argmin(radii))
    return np.array([0.0, 0.0, heights[k]]), float(radii[k])


def sdf_region(config: CalibrationConfig, reach: float, T_world_base_guess: np.ndarray) -> tuple:
    """(lower, upper) world corners of what the hand can reach from anywhere the base may be (m)."""
    r = reach + np.sqrt(3) * config.initial_error_trans + 0.05
    c = np.asarray(T_world_base_guess)[:3]
    return c - r, c + r


def prepare(config: CalibrationConfig, env: Environment, robot: RobotModel | None = None,
            T_world_base_guess: np.ndarray | None = None) -> Setup:
    device = resolve_device(config.device)
    check_memory(config, device)
    robot = robot or RobotModel.load(config.robot)
    reach = reach_radius(robot)
    sdf = None
    if not config.sdf.exact:
        region = None if T_world_base_guess is None else sdf_region(config, reach, T_world_base_guess)
        sdf = build_sdf(env, config.sdf, device, region)
    candidates = make_candidates(env, config.actions, config.sdf)
    model = FilterModel(sdf, robot.cloud, config.filter, device, env=env)
    return Setup(config, env, robot, sdf, candidates, model, device, reach)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, geodesic rotation error rad)."""
    return (float(np.linalg.norm(np.asarray(T_est)[:3] - np.asarray(T_true)[:3])),
            float(se3.geodesic_angle(np.asarray(T_est)[3:], np.asarray(T_true)[3:])))


def event_poses(robot: RobotModel, events: ContactEvents) -> np.ndarray:
    """Gamma(q_j) of the events, (J, 7) poses of the end effector in the base frame."""
    return robot.fk(events.q) if events.count else np.zeros((0, 7))


class Estimator:
    """Particle filter state; `update(action, Gamma(q_j), c_j)` is one update of Alg. 1 lines
    7-15, with the motion noise sigma_t the verifier set after the previous update's action
    (`take_verdict`): the action before, or the one before the validation touches between."""

    def __init__(self, setup: Setup, T_world_base_guess: np.ndarray, seed: int):
        cfg = setup.config
        self.setup = setup
        self.pf = ParticleFilter(setup.model, seed)
        if cfg.prior_covariance:
            self.pf.initialize_gaussian(T_world_base_guess, np.reshape(cfg.prior_covariance, (6, 6)))
        else:
            self.pf.initialize(T_world_base_guess, cfg.initial_error_trans, cfg.initial_error_rot)
        self.estimate = np.asarray(T_world_base_guess, dtype=np.float64)
        self.best = self.estimate  # the refined estimate where the last update made one (Update.best)
        self._draws = np.random.default_rng(seed)  # which particles `drawn` holds
        particles = self.pf.particles_numpy()
        self.covariance = se3.tangent_covariance(particles)
        self.drawn = self._draw(particles)
        self.sigma_scale = 1.0
        self.sigma_scales = {0: 1.0}  # the verdicts' sigma_t scale by action
        self.previous = 0  # the action of the last update
        self.observed: list[ActionEvents] = []
        self._exact: FilterModel | None = None  # the mesh's distances, for convergence.confidence = "information"

    def _draw(self, particles: np.ndarray) -> np.ndarray:
        """(FALLBACK_POSES, 7) of the particles (K, 7) after an update, where a planner that finds
        nothing under their mean plans instead: poses the posterior holds."""
        return particles[self._draws.choice(len(particles), min(FALLBACK_POSES, len(particles)), replace=False)]

    def take_verdict(self, action: int, sigma_scale: float) -> None:
        self.sigma_scales[action] = sigma_scale

    def has_previous_verdict(self) -> bool:
        """Whether the verdict the next update takes its sigma_t from is in."""
        return self.previous in self.sigma_scales

    def update(self, action: int, T_base_ee: np.ndarray, contact: np.ndarray) -> "Update":
        """The events' Gamma(q_j) (J, 7) and c_j (J,) of `action`; sigma_t from the verdict of
        the previous update (or, when it never came, the last one). The Update carries d^{E,j} of the new
        estimate and c_j over the events of the last `convergence.consistency_actions` actions
        (0: all) -- what the verifier checks."""
        f = self.setup.config.filter
        self.sigma_scale = self.sigma_scales.get(self.previous, self.sigma_scale)
        self.previous = action
        t0 = time.perf_counter()
        G = np.asarray(T_base_ee, dtype=np.float64).reshape(-1, 7)
        res = self.pf.step(G, contact, f.sigma_trans0 * self.sigma_scale, f.sigma_rot0 * self.sigma_scale)
        self.estimate, self.covariance = res.estimate, res.covariance
        self.drawn = self._draw(self.pf.particles_numpy())
        self.observed.append(ActionEvents(action, G, np.asarray(contact).astype(bool)))
        refined, information_std = None, None
        if self.setup.config.convergence.confidence == "information":
            refined, information_std = self._refined(res.estimate)
        window = self.setup.config.convergence.consistency_actions
        recent = self.observed[-window:] if window else self.observed
        G_all = np.concatenate([e.T_base_ee for e in recent])
        c_all = np.concatenate([e.contact for e in recent])
        d_e = self.setup.model.distances(res.estimate, G_all)[0] if len(c_all) else np.zeros(0)
        update = Update(action, res, d_e, c_all, self.sigma_scale, time.perf_counter() - t0, self.drawn, refined,
                        information_std)
        self.best = update.best
        return update

    def _refined(self, T_world_base: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(T_world_base refined on every event so far, the 1-sigma (6,) of the contacts'
        information there plus the prior's), or (None, None) while that 1-sigma at T_world_base
        is wider than the fit's box in some direction (refine.max_shift_*: the fit would wander
        there as far as the box lets it) or where the fit stopped at its bound."""
        cfg, rf = self.setup.config, self.setup.config.refine
        if self._exact is None:
            self._exact = FilterModel(None, self.setup.model.cloud, cfg.filter, "cpu", env=self.setup.env)
        contacts = [e.T_base_ee[e.contact] for e in self.observed]
        G = np.concatenate(contacts) if contacts else np.zeros((0, 7))
        box = np.array([rf.max_shift_trans] * 3 + [rf.max_shift_rot] * 3)
        if len(G) < 6 or np.any(self._information_std(T_world_base, G) > box):
            return None, None
        fit = refine_pose(self._exact, T_world_base, self.observed, rf)
        if fit.at_bound:
            return None, None
        return fit.T_world_base, self._information_std(fit.T_world_base, G)

    def _information_std(self, T_world_base: np.ndarray, G: np.ndarray) -> np.ndarray:
        """(6,) the 1-sigma of the contacts' information at T_world_base (Gamma(q_j) (C, 7) of
        the contacts), plus the prior's, m and rad."""
        cfg = self.setup.config
        info = with_prior(information_matrix(self._exact, T_world_base, G, cfg.filter.sigma_p), cfg)
        return np.sqrt(np.clip(np.diag(np.linalg.pinv(info)), 0.0, None))


def with_prior(information: np.ndarray, cfg: CalibrationConfig) -> np.ndarray:
    """The contacts' information (6, 6) plus a stored prior's (`prior_covariance`): the inverse
    of what convergence.confidence = "information" reads as the estimate's covariance."""
    if not cfg.prior_covariance:
        return information
    return information + np.linalg.inv(np.reshape(cfg.prior_covariance, (6, 6)))


class Verifier:
    def __init__(self, config: CalibrationConfig):
        self.monitor = ConvergenceMonitor(config.convergence, config.filter)
        self.information = config.convergence.confidence == "information"

    def handle(self, update: "Update") -> Verdict:
        """C, S and V of the update: of the particles' mean and spread, or with
        convergence.confidence = "information" of the refined estimate and its information's
        1-sigma where the update carries them (not before six contacts)."""
        res = update.result
        if self.information and update.information_std is not None:
            return self.monitor.update(update.refined, update.information_std**2, update.consistency_distance,
                                       update.consistency_contact)
        return self.monitor.update(res.estimate, res.variance, update.consistency_distance,
                                   update.consistency_contact)


@dataclass
class Choice:
    """How one action's touch was chosen, for viewers: `allowed` (D,) bool, the candidates
    within reach under the estimate it was planned from; `score` (D,) their expected variance
    reduction (ActionSelector.variance_reduction; None with the "sparsity" strategy); `planned`
    the candidates whose slide was planned, in order; `feasible` those of them that could be
    done (actions.rate_among weighs them by score per second); `chosen` the one taken, or None
    where none could."""

    action: int
    allowed: np.ndarray
    score: np.ndarray | None
    planned: list[int]
    feasible: list[int] = dataclasses.field(default_factory=list)
    chosen: int | None = None


class Planner:
    """Chooses the next reference contact (Sec. V-B) and plans its slide under the estimate;
    `choice` says how it chose the last one. With `hops` (a driver whose arm waits at an
    action's start: `TouchSlideSkill.parks`, `DriverInfo.parks`) each command may hop from the
    start before."""

    def __init__(self, setup: Setup, seed: int, hops: bool = False):
        self.setup = setup
        self.selector = ActionSelector(setup.candidates, setup.config.actions,
                                       np.random.default_rng(seed + setup.config.actions.seed_offset))
        # its own IK restarts: two planners of one run (in process, as a service) plan alike
        # whatever else used the robot model before
        self._ik_rng = np.random.default_rng((seed, setup.config.actions.seed_offset, 1))
        self.action = 0
        self.hand_points = setup.robot.cloud.points.astype(np.float64)  # where a tilted hand leads
        self.reach_centre, self.reach_about_centre = reach_sphere(setup.robot)
        self.choice: Choice | None = None
        self.hops = hops
        self._last: SlideCommand | None = None
        # the command whose start the arm waits at (`ended`) and its route from home: the next
        # action may hop from there
        self.parked: tuple[SlideCommand, np.ndarray] | None = None

    def _ik(self, T_base_ee, q_seed):
        # fewer restarts than the driver: a candidate that needs many is not worth planning
        q = self.setup.robot.ik(T_base_ee, q_seed, restarts=2, rng=self._ik_rng)
        return None if q is None or self.setup.robot.self_violation(q) else q

    def handle(self, T_world_base_estimate: np.ndarray, covariance: np.ndarray | None = None,
               away_from: np.ndarray | None = None, min_distance: float = 0.0,
               across: np.ndarray | None = None, only: np.ndarray | None = None,
               tries: int = 400, fallback: bool = True, drawn: np.ndarray | None = None) -> tuple[int, SlideCommand]:
        """The next action from the estimate and its particles' covariance (6, 6) (m, rad); with
        away_from (K, 3), only at candidates at least min_distance (m) from those world points;
        with across (N, 3), only where the normal is at least 45 deg from each of those; with
        only (D,) bool, only at those candidates. At most `tries` candidates are planned; with
        fallback, then under `drawn` (K, 7), poses drawn from the particles, or without them
        under poses drawn from the covariance (plan_with_fallback)."""
        self.action += 1
        self.choice = Choice(self.action, np.zeros(len(self.setup.candidates.r), dtype=bool), None, [])

        def plan_under(T, n, among=None):
            i, cmd = self._plan(T, covariance, n, away_from, min_distance, across, only,
                                spread_about=T_world_base_estimate, arm_among=among)
            if among is not None:  # under one of the poses the particles hold: from home
                cmd = dataclasses.replace(cmd, hop_from=0, hop_via_base=None)
            return i, cmd
        if not fallback:
            planned = plan_under(np.asarray(T_world_base_estimate), tries)
        else:
            planned = plan_with_fallback(plan_under, np.asarray(T_world_base_estimate), covariance, self.selector.rng,
                                         tries, drawn)
        self._last = planned[1]
        return planned

    def ended(self, outcome: Outcome) -> None:
        """The last planned action's end, as the driver reports it: after a touch or a miss a
        driver that parks (mujoco.park_timeout) waits at its start; after an abort the arm went
        home; a refused action never moved the arm."""
        if outcome.kind in (OutcomeKind.TOUCHED, OutcomeKind.MISSED):
            route = None
            if self.hops and self._last is not None and self.setup.config.mujoco.park_timeout > 0:
                route = command_route(self.setup.robot, self._last)
            self.parked = None if route is None else (self._last, route)
        elif outcome.kind == OutcomeKind.ABORTED:
            self.parked = None

    def _hop(self, cmd: SlideCommand, clearance_of, arm_clearance_of, least_of, clearance: float) -> SlideCommand:
        """cmd with the way to its start from the start the arm waits at, where that way is clear
        (as a transit: `clearance` m, hand and arm) and takes less time than going home first."""
        s, (before, route_before) = self.setup, self.parked
        robot, mj = s.robot, s.config.mujoco
        route = command_route(robot, cmd)
        if route is None:
            return cmd
        T_to = command_start(cmd, robot.tip_ee)
        via = hop_via(command_start(before, robot.tip_ee), before.n_base, T_to, cmd.n_base)
        qs = hop_joint_path(robot, route_before[-1], via, T_to, route[-1])
        if qs is None or robot.self_violation(qs):
            return cmd
        # (the way home from a start, its route reversed, leaves it slowly: TouchSlideSkill._back_home)
        home_first = (travel_time(robot, route_before, TRANSIT_BACKOFF, mj.transit_speed, mj.near_speed)
                      + travel_time(robot, route, cmd.slow_distance, mj.transit_speed, mj.near_speed))
        if travel_time(robot, qs, 0.0, mj.transit_speed, mj.near_speed) >= home_first:  # (not even all fast)
            return cmd
        poses = robot.fk(qs)
        gaps = clearance_of(poses)
        if arm_clearance_of is not None:
            gaps = np.minimum(gaps, arm_clearance_of(qs))
        if np.any(gaps < min(clearance, gaps[0])):  # (it starts near the object: only not deeper than there)
            return cmd
        slow = slow_stretch(poses, least_of(poses, qs), s.config.actions.slow_clearance)
        if travel_time(robot, qs, slow, mj.transit_speed, mj.near_speed, TRANSIT_BACKOFF) >= home_first:
            return cmd
        return dataclasses.replace(cmd, hop_from=before.action, hop_via_base=via, hop_slow_distance=slow)

    def _duration(self, cmd: SlideCommand) -> float:
        """s of robot time the driver will take for cmd to the end of its slide, what
        mujoco.max_action_time limits, at most: its way in from home (from the start the arm
        waits at, home first: a hop is planned only where it is quicker, and where the arm
        cannot follow it the driver goes home first), its approach to the overshoot's end, its
        slide (its slow stretch at slide_near_speed)."""
        robot, mj = self.setup.robot, self.setup.config.mujoco
        route = command_route(robot, cmd)
        if route is None:
            return 0.0  # (the driver refuses it at once)
        way_in = travel_time(robot, route, cmd.slow_distance, mj.transit_speed, mj.near_speed)
        if self.parked is not None:
            way_in += travel_time(robot, self.parked[1], TRANSIT_BACKOFF, mj.transit_speed, mj.near_speed)
        slide = (cmd.max_slide - cmd.slow_slide) / mj.slide_speed + cmd.slow_slide / mj.slide_near_speed
        return (way_in + (cmd.standoff + cmd.overshoot) / mj.approach_speed + slide
                + 2 * self.setup.config.contact.tare_time)

    def _plan(self, est: np.ndarray, covariance: np.ndarray | None, max_tries: int, away_from: np.ndarray | None = None,
              min_distance: float = 0.0, across: np.ndarray | None = None,
              only: np.ndarray | None = None, *, spread_about: np.ndarray,
              arm_among: np.ndarray | None = None) -> tuple[int, SlideCommand]:
        """Plan under the pose est; the spread its uncertainty allows (where the way goes slowly,
        where an arm link may meet the object first) is about spread_about, the filter's
        estimate, even when est is a pose drawn from it: the truth may lie anywhere in the
        filter's spread, and a spread about a drawn pose 1-2 sigma off left the UR5's upper arm
        to meet the table at transit speed (benchmarks/ACCURACY.md). With arm_among (K, 7), the
        arm's links keep their clearance under each of those poses too, and the way goes slowly
        where any of them brings the hand or the arm near (the UR5's upper arm, planned under one
        particle 17 cm off with the arm checked under it alone, met the table at 45.8 N). A plan
        whose action would outlast mujoco.max_action_time is not made."""
        s, c = self.setup, self.setup.candidates

        def clearance(G):
            return s.model.distances(est[None], G)[0]

        # keep the start and the transit clear by what the estimate may be off (translation std
        # plus the rotation's std at arm's length), capped at 1 cm so that early, uncertain
        # actions stay possible: a collision on the way is detected and reported anyway, and the
        # transit goes slowly where that uncertainty brings the object within reach
        uncertainty = 0.0
        if covariance is not None:
            std = np.sqrt(np.diag(covariance))
            uncertainty = float(std[:3].max() + 0.5 * std[3:].max())
        margin = min(0.01, uncertainty)
        # the poses the uncertainty allows, for where the arm may move fast (actions.least_clearance)
        spread = est[None] if covariance is None else spread_poses(np.asarray(spread_about, dtype=np.float64),
                                                                   covariance)

        def arm_field(poses, qs):  # (len(poses), K): each posture's least field value under each pose
            pts = np.stack([s.robot.arm_points_base(q) for q in qs])  # (K, P, 3); one query for all
            return s.model.field_samples(poses, pts.reshape(-1, 3)).reshape(-1, *pts.shape[:2]).min(axis=2)

        arm_clearance = None
        arm_poses = est[None] if arm_among is None else np.concatenate([est[None], arm_among])
        if s.sdf is not None:  # (with the exact mesh distances of sdf.exact the arm is not checked)
            def arm_clearance(qs):
                return arm_field(arm_poses, qs).min(axis=0)

        def least(G, qs=None):
            hand = least_clearance(s.model.distances(spread, G))
            if arm_among is not None:
                hand = np.minimum(hand, s.model.distances(arm_among, G).min(axis=0))
            if qs is None or s.sdf is None:
                return hand
            arm = least_clearance(arm_field(spread, qs))
            if arm_among is not None:
                arm = np.minimum(arm, arm_field(arm_among, qs).min(axis=0))
            return np.minimum(hand, arm)

        def arm_first(q_contact, T_contact, n, standoff):
            # under each pose of the spread: where along the approach line (1 cm steps from the
            # start to the overshoot's end) the hand first meets the object, and whether an arm
            # point (those at the contact posture, carried along the line) meets it there or
            # before. (Under a pose where the hand misses, the arm going on past an edge is what
            # any miss risks: not counted, or early actions find none to plan.)
            travel = np.arange(-standoff, s.config.actions.overshoot + 1e-9, 0.01)  # m past r
            G = np.repeat(T_contact[None], len(travel), axis=0)
            G[:, :3] -= travel[:, None] * n
            hand = s.model.distances(spread, G)  # (13, S)
            pts = (s.robot.arm_points_base(q_contact)[None] - travel[:, None, None] * n).reshape(-1, 3)
            arm = s.model.field_samples(spread, pts).reshape(len(spread), len(travel), -1).min(axis=2)
            touched = hand <= 0.0
            first = np.where(touched.any(axis=1), np.argmax(touched, axis=1), -1)
            return bool(np.any((arm <= 0.0) & (np.arange(len(travel))[None] <= first[:, None])))

        def transit_path(way, q_start):  # what the driver will move along
            qs = transit_joint_path(s.robot, way, q_start)
            return None if qs is None or s.robot.self_violation(qs) else (qs, s.robot.fk(qs))

        why: collections.Counter = collections.Counter()  # what made the candidates checked infeasible
        seconds: dict[int, float] = {}  # each feasible plan's robot time (`_duration`), by id

        def feasible(i, slide_world):
            self.choice.planned.append(i)
            plan, reason = plan_slide(self.action, c.r[i], c.n[i], slide_world, est, self._ik, clearance,
                                      s.robot.tip_ee, s.robot.config.approach_axis_ee, s.config.actions,
                                      s.robot.T_base_home, margin, arm_clearance, s.config.actions.slow_clearance,
                                      transit_path, self.hand_points, least,
                                      None if arm_clearance is None or covariance is None else arm_first)
            if plan is None:
                why[reason] += 1
                return None
            plan = dataclasses.replace(plan, slow_slide=slide_slow_stretch(plan, SPREAD_SIGMAS * uncertainty, clearance,
                                                                           s.robot.tip_ee))
            if self.parked is not None:
                plan = self._hop(plan, clearance, arm_clearance, least, s.config.actions.clearance + margin)
            seconds[id(plan)] = self._duration(plan)
            if seconds[id(plan)] > s.config.mujoco.max_action_time:
                why["slower than mujoco.max_action_time"] += 1
                return None
            self.choice.feasible.append(i)
            return plan

        # candidates beyond the arm's reach from the estimated base are not worth an IK solve
        r_base = se3.transform_points(se3.inverse(est), c.r)
        score = None  # (only the "uncertainty" strategy reads it)
        if covariance is not None and s.config.actions.strategy == "uncertainty":
            cv = s.config.convergence
            score = self.selector.variance_reduction(est, covariance, s.config.filter.sigma_p,
                                                     np.array([cv.theta_std_trans] * 3 + [cv.theta_std_rot] * 3))
        allowed = np.linalg.norm(r_base - self.reach_centre, axis=1) < 0.95 * self.reach_about_centre
        if away_from is not None and len(away_from):
            near = np.linalg.norm(c.r[:, None, :] - np.asarray(away_from)[None], axis=2).min(axis=1)
            allowed &= near >= min_distance
        if only is not None:
            allowed &= only
        if across is not None and len(across):
            allowed &= np.abs(c.n @ np.asarray(across).T).max(axis=1) < np.cos(np.pi / 4)
        if uncertainty > UNDERSIDE_UNCERTAINTY:
            # the way under a surface passes close beneath it: while its place is that uncertain,
            # the hand hits it on the way (benchmarks/DECISIONS.md)
            allowed &= c.n[:, 2] > -0.5
        self.choice.allowed, self.choice.score = allowed, score  # under the last pose planned from
        try:
            i, plan = self.selector.select(feasible, allowed=allowed, score=score, max_tries=max_tries,
                                           duration=lambda plan: seconds[id(plan)])
            self.choice.chosen = i
            return i, plan
        except RuntimeError as exc:
            tally = ", ".join(f"{n} {reason}" for reason, n in why.most_common())
            raise RuntimeError(f"{exc} of {int(allowed.sum())} within reach" + (f" ({tally})" if tally else "")
                               ) from None


UNDERSIDE_UNCERTAINTY = 0.02  # m: no touch from below (world normal z < -0.5) while the estimate is less sure
FALLBACK_POSES = 8  # poses drawn from the particles, where nothing is feasible under their mean
FALLBACK_TRIES = 100  # candidates checked under each


def plan_with_fallback(plan_under: Callable[[np.ndarray, int, np.ndarray | None], tuple[int, SlideCommand]],
                       T_world_base: np.ndarray,
                       covariance: np.ndarray | None, rng: np.random.Generator, tries: int = 400,
                       drawn: np.ndarray | None = None) -> tuple[int, SlideCommand]:
    """plan_under(T_world_base, max_tries, None) under the estimate, else plan_under(T,
    FALLBACK_TRIES, drawn) under each pose T of `drawn` (K, 7), poses drawn from the particles,
    or without them FALLBACK_POSES drawn from N(estimate, covariance) in its tangent space (x, y,
    z, roll, pitch, yaw). The mean of a spread posterior can be a pose under which no candidate
    is reachable and clear, while poses the particles hold are as plausible and leave some
    (benchmarks/DECISIONS.md): after the UR5's first touch from 17 cm off, the mean put its
    fingers 2 cm into the table (benchmarks/ACCURACY.md). plan_under keeps the way safe under all
    of `drawn`, and the driver guards it.
    Raises RuntimeError when none of them has a feasible candidate either."""
    try:
        return plan_under(T_world_base, tries, None)
    except RuntimeError as exc:
        if covariance is None:
            raise
        first = exc
    if drawn is None or not len(drawn):
        drawn = np.stack([se3.compose(T_world_base, se3.pose_from_xyz_rpy(rng.multivariate_normal(np.zeros(6),
                                                                                                  covariance)))
                          for _ in range(FALLBACK_POSES)])
    for k, T in enumerate(drawn):
        try:
            plan = plan_under(T, FALLBACK_TRIES, drawn)
        except RuntimeError:
            continue
        log.warning("%s under the estimate; planned under pose %d of %d drawn from its spread",
                    first, k + 1, len(drawn))
        return plan
    raise RuntimeError(f"{first} under the estimate, nor under {len(drawn)} poses drawn from its spread")


@dataclass
class Update:
    """One estimator update as the Estimate message reports it: the step, d^{E,j} and c_j of the
    consistency window (of the particles' mean: V keeps the filter's own health), the sigma_t scale the step
    used, its wall time (s), and poses drawn from its particles (K, 7) (`Estimator.drawn`). With
    convergence.confidence = "information": the estimate refined on every event so far (7,) and
    the 1-sigma of the contacts' information there (6,) (m, rad), or None (`Estimator._refined`)."""

    action: int
    result: StepResult
    consistency_distance: np.ndarray
    consistency_contact: np.ndarray
    sigma_scale: float
    update_time_s: float
    drawn: np.ndarray
    refined: np.ndarray | None = None
    information_std: np.ndarray | None = None

    @property
    def best(self) -> np.ndarray:
        """The pose to act on and to check: the refined estimate where there is one."""
        return self.result.estimate if self.refined is None else self.refined


def make_record(action: int, candidate: int, outcome: Outcome, contact: np.ndarray, estimate: np.ndarray, ess: float,
                stages: int, verdict: Verdict, wall_time_s: float,
                T_world_base_true: np.ndarray | None = None, T_base_ee: np.ndarray | None = None,
                covariance: np.ndarray | None = None) -> ActionRecord:
    """The ActionRecord of one iteration, from its parts wherever they were computed (in this
    process, or in three services whose messages the launcher follows). estimate: the run's
    after the update (Update.best); contact: c_j (J,); T_base_ee: Gamma(q_j) (J, 7); covariance:
    (6, 6), the particles' after the update."""
    contact = np.asarray(contact)
    r = ActionRecord(action, candidate, outcome, len(contact), int(np.sum(contact)), verdict.sigma_scale, verdict,
                     np.asarray(estimate), ess, wall_time_s, stages=stages,
                     T_base_ee=None if T_base_ee is None else np.asarray(T_base_ee, dtype=np.float64).reshape(-1, 7),
                     contact=contact.astype(bool),
                     covariance=None if covariance is None else np.asarray(covariance, dtype=np.float64).reshape(6, 6))
    if T_world_base_true is not None:
        r.translation_error_m, r.rotation_error_rad = pose_errors(estimate, T_world_base_true)
    return r


class StopRule:
    """When the criteria end a run: C, S and V held `validation.check_after` times in a row, after
    which validation touches decide (`resume()` after a failed one restarts the count), or, without
    such checks (check_after 0, no touches, or none that can be planned: `ungate()`), the paper's
    `convergence.consecutive` times in a row. The verifier's own count runs on regardless."""

    def __init__(self, config: CalibrationConfig):
        self.consecutive = config.convergence.consecutive
        self.gated = config.validation.check_after > 0 and config.validation.touches > 0
        self.count = config.validation.check_after if self.gated else self.consecutive
        self._since = 0  # actions since the run resumed

    def take(self, verdict: Verdict) -> bool:
        """One action's verdict: whether the run stops (or goes to its checks) after it."""
        self._since += 1
        return min(verdict.consecutive, self._since) >= self.count

    def resume(self) -> None:
        self._since = 0

    def ungate(self) -> None:
        self.gated, self.count = False, self.consecutive


class EstimationLoop:
    """The estimator and the verifier of one run, fed one action's events at a time: live
    (run_calibration), in replay and in the sweep, so that all three compute the same. The
    update of action k uses the sigma_t scale the verifier gave after action k-1, as the
    estimator service applies it; `converged` once the stop rule holds (`stop`; with checks, they
    are the planner's to make). `records` holds an ActionRecord per action, with the errors
    against the truth when it is known."""

    def __init__(self, setup: Setup, T_world_base_guess: np.ndarray, seed: int,
                 T_world_base_true: np.ndarray | None = None):
        self.estimator, self.verifier = Estimator(setup, T_world_base_guess, seed), Verifier(setup.config)
        self.T_world_base_true = T_world_base_true
        self.records: list[ActionRecord] = []
        self.stop = StopRule(setup.config)
        self.converged = False

    def update(self, action: int, candidate: int, outcome: Outcome, T_base_ee: np.ndarray, contact: np.ndarray,
               t_start: float | None = None) -> tuple[Update, Verdict]:
        """One action: its events' Gamma(q_j) (J, 7) and c_j (J,). t_start: when the action
        began (perf_counter), for the record's wall time; default now."""
        ta = time.perf_counter() if t_start is None else t_start
        update = self.estimator.update(action, T_base_ee, contact)
        v = self.verifier.handle(update)
        self.estimator.take_verdict(action, v.sigma_scale)
        res = update.result
        self.records.append(make_record(action, candidate, outcome, contact, update.best, res.ess, res.stages, v,
                                        time.perf_counter() - ta, self.T_world_base_true, T_base_ee, res.covariance))
        self.converged = self.stop.take(v)
        return update, v


# touches made for each validation touch asked for, at the most: the inconclusive ones are made up for
_CHECK_ATTEMPTS = 2
# candidates planned for one validation touch, under the final estimate only, as many as for an
# action: with 100, two of 17 MuJoCo runs (shelf and nightstand, seed 2) found none of their 519
# and 347 places feasible and stopped unchecked by the paper's count, four actions later; with 400
# both were checked (benchmarks/ACCURACY.md). Where none is feasible the search takes minutes
_CHECK_TRIES = 400


class RunControl:
    """The planner's side of the loop: `next(estimate, covariance)` gives the next (candidate,
    command), or None once the run stops, with `stop_reason` saying why; `done(candidate,
    outcome, verdict)` takes each action's end. Once the stop rule holds, the run goes on with
    `validation.touches` validation touches of the final estimate (commands with
    validation=True), at least `validation.min_distance` from every place commanded before, each
    taken in by `checked(candidate, events)`; `validation` holds them. With
    `validation.check_after`, a failed touch sends the run back to its actions (`failed_rounds`
    keeps those checks), and the checks of a later estimate decide. The planner service,
    run_calibration and `selfcal verify` share it."""

    def __init__(self, planner: Planner, max_actions: int, validation: ValidationConfig | None = None):
        self.planner, self.max_actions = planner, max_actions
        self.actions = 0  # completed, validation touches not counted
        self.converged = False
        self.stop_reason: str | None = None
        self.validation_config = validation
        self.validation: Validation | None = None  # once the checks begin
        self.failed_rounds: list[Validation] = []  # checks that sent the run back to its actions
        self.rule = StopRule(planner.setup.config)
        self._T_checked: np.ndarray | None = None
        self._commanded: list[np.ndarray] = []  # the planned place (world, m) of every command
        self._exact: FilterModel | None = None
        self._interior: np.ndarray | None = None  # (D,) bool: where a check may touch

    def next(self, T_world_base: np.ndarray, covariance: np.ndarray | None,
             drawn: np.ndarray | None = None) -> tuple[int, SlideCommand] | None:
        """The next action or check under the estimate, its covariance and poses drawn from its
        particles (Estimator.drawn), or None once the run stops."""
        if self.stop_reason is None and self.actions >= self.max_actions:
            self.stop_reason = STOP_MAX_ACTIONS
        if self.stop_reason is not None:
            return self._next_check(T_world_base, covariance, drawn)
        try:
            cand, cmd = self.planner.handle(T_world_base, covariance, drawn=drawn)
        except RuntimeError as exc:
            log.warning("stopping: %s", exc)
            self.stop_reason = f"planner: {exc}"
            return None
        self._commanded.append(self.planner.setup.candidates.r[cand])
        return cand, cmd

    def verify_only(self) -> None:
        """No calibration: the pose given to next() is checked at once (`selfcal verify`)."""
        self.converged, self.stop_reason = True, "verify"
        self.rule.ungate()  # the checks report; there is no run to go back to

    def _next_check(self, T_world_base: np.ndarray, covariance: np.ndarray | None, drawn: np.ndarray | None):
        vc = self.validation_config
        if not self.converged or vc is None or vc.touches == 0:
            return None
        if self.validation is None:
            self.validation = Validation([], vc.tolerance, vc.touches)
            self._T_checked = np.asarray(T_world_base, dtype=np.float64).copy()
            s = self.planner.setup
            self._interior = check_places(s.env, s.candidates)
        if self.rule.gated and (failed := self.validation.failed()):
            c = failed[0]
            return self._resume(T_world_base, covariance, drawn, f"validation touch {c.action} " + (
                "met nothing" if c.error is None else f"off by {c.error * 1e3:.1f} mm"))
        # an inconclusive touch (aborted or refused without a contact) is made up for, up to as
        # many again as were asked for
        if (self.validation.conclusive >= vc.touches
                or len(self.validation.checks) >= _CHECK_ATTEMPTS * vc.touches):
            return None
        away = np.array(self._commanded).reshape(-1, 3)
        # each check across the faces the ones before touched, while there are such faces: a
        # pose error shows along the normals touched
        normals = self.planner.setup.candidates.n[[c.candidate for c in self.validation.checks]]
        try:
            try:
                cand, cmd = self.planner.handle(self._T_checked, covariance, away, vc.min_distance, normals,
                                                self._interior, _CHECK_TRIES, fallback=False)
            except RuntimeError:
                self.planner.action -= 1
                cand, cmd = self.planner.handle(self._T_checked, covariance, away, vc.min_distance,
                                                only=self._interior, tries=_CHECK_TRIES, fallback=False)
        except RuntimeError as exc:  # no place left this far from the others
            log.warning("validation: %d of %d touches planned: %s", len(self.validation.checks), vc.touches, exc)
            self.validation_config = dataclasses.replace(vc, touches=self.validation.conclusive)
            if self.rule.gated and not self.validation.conclusive:
                # nothing can check this estimate: the paper's count stops the run instead
                self.rule.ungate()
                return self._resume(T_world_base, covariance, drawn, "no validation touch could be planned",
                                    failed=False)
            return None
        self._commanded.append(self.planner.setup.candidates.r[cand])
        return cand, dataclasses.replace(cmd, validation=True)

    def _resume(self, T_world_base: np.ndarray, covariance: np.ndarray | None, drawn: np.ndarray | None, why: str,
                failed: bool = True):
        """Back to the run's actions; after a failed check, C, S and V count again from none."""
        log.warning("validation: %s; the calibration goes on", why)
        if failed:
            self.failed_rounds.append(self.validation)
            self.validation = None
            self.rule.resume()
        self.converged, self.stop_reason = False, None
        return self.next(T_world_base, covariance, drawn)

    @property
    def report(self) -> Validation | None:
        """The validation touches for the result: the last round's, with the failed checks of
        the rounds before it (`earlier`); None where none was made."""
        earlier = [c for r in self.failed_rounds for c in r.checks]
        if self.validation is not None:
            return dataclasses.replace(self.validation, earlier=earlier)
        tolerance = self.planner.setup.config.validation.tolerance
        return Validation([], tolerance, 0, earlier) if earlier else None

    def checked(self, candidate: int, events: ContactEvents) -> Check:
        """A validation touch's events: its error under the final estimate, on the exact mesh."""
        s = self.planner.setup
        if self._exact is None:
            self._exact = FilterModel(None, s.model.cloud, s.config.filter, "cpu", env=s.env)
        self.planner.selector.report(candidate, events.outcome)
        self.planner.ended(events.outcome)
        pose = first_contact(event_poses(s.robot, events), events.contact)
        check = Check(events.action, s.candidates.r[candidate].copy(), str(events.outcome),
                      check_error(self._exact, self._T_checked, pose), int(np.sum(events.contact)), candidate, pose)
        self.validation.checks.append(check)
        return check

    def stop(self, reason: str) -> None:
        """End the run from outside the loop (a dead service, a timeout, a stop request)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self.validation_config = None  # and no validation touches after it

    def done(self, candidate: int, outcome: Outcome, verdict: Verdict) -> None:
        self.planner.selector.report(candidate, outcome)
        self.planner.ended(outcome)
        self.actions += 1
        if self.rule.take(verdict):
            self.converged, self.stop_reason = True, STOP_CONVERGED


def run_validation(setup: Setup, driver, T_world_base: np.ndarray, seed: int, covariance: np.ndarray | None = None,
                   progress: Callable[[Check], None] | None = None) -> Validation:
    """The validation touches of T_world_base (7,) alone, no calibration (`selfcal verify`):
    RunControl's, as after a run's convergence. progress(check) sees each one."""
    control = RunControl(Planner(setup, seed, getattr(driver, "parks", False)), 0, setup.config.validation)
    control.verify_only()
    while (planned := control.next(T_world_base, covariance)) is not None:
        check = control.checked(planned[0], driver.execute(planned[1]))
        if progress:
            progress(check)
    driver.go_home()
    return control.validation or Validation([], setup.config.validation.tolerance, 0)


def run_calibration(
    setup: Setup,
    driver,
    T_world_base_guess: np.ndarray,
    seed: int,
    T_world_base_true: np.ndarray | None = None,
    progress: Callable[[ActionRecord], None] | None = None,
    observer: Callable[[ActionRecord, SlideCommand, ContactEvents, Estimator, Update, Choice], None] | None = None,
) -> dict:
    """The loop of Alg. 1 until the verifier terminates or max_actions. `driver` is a
    drivers.TouchDriver; its `stats()` are added to the result. The truth, when given, is only
    used for reporting errors. observer(record, command, events, estimator, update, choice), when
    given, sees each action whole (a viewer, a recorder)."""
    cfg = setup.config
    t0 = time.perf_counter()
    loop = EstimationLoop(setup, T_world_base_guess, seed, T_world_base_true)
    control = RunControl(Planner(setup, seed, getattr(driver, "parks", False)), cfg.max_actions, cfg.validation)
    estimator = loop.estimator
    while True:
        ta = time.perf_counter()
        planned = control.next(estimator.best, estimator.covariance, estimator.drawn)
        if planned is None:
            break
        cand, cmd = planned
        events = driver.execute(cmd)
        if cmd.validation:  # never for the filter
            check = control.checked(cand, events)
            log.info("validation touch %d: %s, error %s", check.action, check.outcome,
                     "none (no contact)" if check.error is None else f"{check.error * 1e3:.2f} mm")
            continue
        update, verdict = loop.update(cmd.action, cand, events.outcome, event_poses(setup.robot, events),
                                      events.contact, t_start=ta)
        control.done(cand, events.outcome, verdict)
        if progress:
            progress(loop.records[-1])
        if observer:
            observer(loop.records[-1], cmd, events, estimator, update, control.planner.choice)
    result = make_result(cfg, loop.records, T_world_base_guess, T_world_base_true, control.converged,
                         control.stop_reason, time.perf_counter() - t0, setup.device, seed,
                         assess_run(cfg, setup.env, setup.model.cloud, loop.records, T_world_base_true,
                                    control.report), control.report)
    result.update(driver.stats())  # the actions' robot time: not the way home after the last one
    driver.go_home()
    return result


def assess_run(cfg: CalibrationConfig, env: Environment, cloud, history: list[ActionRecord],
               T_world_base_true: np.ndarray | None = None, validation: Validation | None = None) -> Assessment | None:
    """The run's final estimate -- the filter's last, refined on the exact mesh when
    refine.enabled -- and its quality (quality.assess), from its action records; None before
    the first update. cloud: the hand's EndEffectorCloud, the one the filter used. With the truth
    (a simulation), the contacts' residuals there too: which touches were not of the object.
    The validation touches, when given, are judged again at a refinement; one that fails the
    touches its filter's estimate passed is rejected (the estimate stays the filter's)."""
    if not history or history[-1].covariance is None:
        return None
    exact = FilterModel(None, cloud, cfg.filter, "cpu", env=env)
    T, refinement = history[-1].estimate, None
    observed = observability(exact, T, history, cfg.filter.sigma_p, cfg.quality)
    # a direction the contacts barely constrain is the particles' to hold, not the fit's: it
    # would wander there as far as its bounds (a 3-action run: 1.5 cm off -> 3.3 cm)
    judged = None
    if cfg.refine.enabled and observed.excited:
        refinement = refine_pose(exact, T, history, cfg.refine)
        judged = None if validation is None else validation.judged_at(exact, refinement.T_world_base, "refined")
        if judged is not None and validation.passed and not judged.passed:
            # the touches are data the fit never saw: where they contradict it and not the
            # filter, the fit went where the run's contacts leave the pose free
            refinement = dataclasses.replace(refinement, rejected=(
                f"it predicts the validation touches {100 * judged.max_abs_error:.2f} cm off, the filter's estimate "
                f"{100 * validation.max_abs_error:.2f} cm (tolerance {100 * validation.tolerance:.2f} cm)"))
            judged = None
        else:
            T, observed = refinement.T_world_base, observability(exact, refinement.T_world_base, history,
                                                                 cfg.filter.sigma_p, cfg.quality)
    covariance = history[-1].covariance
    if refinement is not None and not refinement.rejected and cfg.convergence.confidence == "information":
        # the reported pose is the refined one, and its uncertainty what C read: the contacts'
        # information there (the particles' spread is the filter mean's)
        covariance = np.linalg.pinv(with_prior(observed.information, cfg))
    out = assess(exact, T, covariance, history, cfg.filter.sigma_p, cfg.quality, refinement, observed)
    if T_world_base_true is not None:
        out = dataclasses.replace(out, truth_residuals=residuals(exact, T_world_base_true, history, cfg.quality))
    if judged is not None:
        out = dataclasses.replace(out, validation=judged)
    return out


def prior_from_result(result: dict, cfg: CalibrationConfig) -> tuple[np.ndarray, tuple[float, ...]]:
    """(X_0 (7,), the prior_covariance key's 36 numbers) from a stored result.json: its estimate,
    and its covariance inflated by prior_inflation with the prior_min_std_* floors added.
    ValueError naming what is missing."""
    try:
        T = se3.pose(result["estimate"]["xyz"], result["estimate"]["quat_xyzw"])
        P = np.asarray(result["covariance"], dtype=np.float64).reshape(6, 6)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"no estimate with a 6x6 covariance in it ({exc!r}): a result.json of this version") from None
    floor = np.array([cfg.prior_min_std_trans] * 3 + [cfg.prior_min_std_rot] * 3)
    P = cfg.prior_inflation**2 * 0.5 * (P + P.T) + np.diag(floor**2)
    return T, tuple(float(x) for x in P.reshape(-1))


def make_result(cfg: CalibrationConfig, history: list[ActionRecord], T_world_base_guess: np.ndarray,
                T_world_base_true: np.ndarray | None, converged: bool, stop_reason: str, wall_time_s: float,
                device: str, seed: int, quality: Assessment | None = None,
                validation: Validation | None = None) -> dict:
    """result.json of a run, from its action records (in one process or from the pipeline's
    messages), the assessment of its estimate (assess_run) and its validation touches, when
    made (judged at the refinement, where the assessment has them so). Failed validation touches
    are a warning of the quality: the result is not trusted."""
    if quality is not None and quality.validation is not None:
        validation = quality.validation
    est = quality.T_world_base if quality is not None else (
        history[-1].estimate if history else np.asarray(T_world_base_guess))
    pose_json = lambda T: {"xyz": [float(x) for x in T[:3]], "quat_xyzw": [float(x) for x in T[3:]]}  # noqa: E731
    result = {
        "estimate": pose_json(est),
        "initial_guess": pose_json(np.asarray(T_world_base_guess)),
        "truth": pose_json(np.asarray(T_world_base_true)) if T_world_base_true is not None else None,
        "translation_error_m": None,
        "rotation_error_rad": None,
        "actions": len(history),
        "contacts_per_action": float(np.mean([h.contacts for h in history])) if history else 0.0,
        "events_per_action": float(np.mean([h.events for h in history])) if history else 0.0,
        "converged": converged,
        "stop_reason": stop_reason,
        "wall_time_s": wall_time_s,
        "device": device,
        "particles": cfg.filter.particles,
        "seed": seed,
        "config": cfg.to_dict(),
        "history": [
            {
                "action": h.action, "status": str(h.outcome), "events": h.events, "contacts": h.contacts,
                "sigma_scale": h.sigma_scale, "confident": h.verdict.confident, "stable": h.verdict.stable,
                "consistent": h.verdict.consistent, "consecutive": h.verdict.consecutive,
                "std": [float(x) for x in h.verdict.std], "ess": h.ess, "stages": h.stages,
                "wall_time_s": h.wall_time_s,
                "translation_error_m": h.translation_error_m, "rotation_error_rad": h.rotation_error_rad,
            }
            for h in history
        ],
    }
    if T_world_base_true is not None:
        result["translation_error_m"], result["rotation_error_rad"] = pose_errors(est, T_world_base_true)
    if quality is not None and quality.truth_residuals is not None:
        false = quality.truth_residuals.action[np.abs(quality.truth_residuals.distance) > FALSE_CONTACT_M]
        result["false_contacts"] = int(len(false))
        for h in result["history"]:
            h["false_contacts"] = int(np.sum(false == h["action"]))
    if quality is not None:
        result["std"], result["covariance"] = quality.std.tolist(), quality.covariance.tolist()
        result["quality"] = quality.to_json()
        if quality.refinement is not None:
            result["refinement"] = quality.refinement.to_json()
        if validation is not None and not validation.passed:
            failed = validation.failed()
            result["quality"]["warnings"].append(
                f"validation: {len(failed)} of {len(validation.checks)} touches off by more than "
                f"{100 * validation.tolerance:.2f} cm or without contact" if validation.checks else
                "validation: no validation touch could be planned" if validation.planned else
                f"validation: {len(validation.earlier)} checks failed and the run ended before it checked again")
            result["quality"]["trusted"] = False
    if validation is not None:
        result["validation"] = validation.to_json()
    return result
