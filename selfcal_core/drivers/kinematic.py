"""A driver without physics: the exact touch simulator.

It alone knows the true T_world_base. It executes a `SlideCommand` (given in the base frame) on
the true geometry -- the hand's mesh against the object's mesh, exact point-to-mesh distances,
never the estimator's SDF -- and reports what a real arm would: joint angles from IK of the
hand's true pose, and whether it is in contact, at fixed intervals of travel."""

from __future__ import annotations

import numpy as np
import trimesh
import warp as wp

from .. import kernels, se3
from ..actions import ee_pose_for_tip, interpolate_poses, transit_waypoints
from ..config import SimConfig
from ..environment import Environment
from ..robot import RobotModel
from ..types import ContactEvents, Outcome, SlideCommand

__all__ = ["KinematicTouchSimulator", "make"]

_STEP = 0.002  # slide step (m): the hand follows the surface at this granularity
_MAX_LIFT = 0.02  # a slide that has to climb more than this is blocked


class KinematicTouchSimulator:
    def __init__(self, robot: RobotModel, env: Environment, T_world_base_true: np.ndarray, config: SimConfig,
                 seed: int = 0):
        self.robot, self.config = robot, config
        self.T_world_base = np.asarray(T_world_base_true, dtype=np.float64)
        self.rng = np.random.default_rng(seed)
        self.device = "cpu"
        self._env_mesh = kernels.make_mesh(env.mesh.vertices, env.mesh.faces, self.device)
        self._hand_mesh = kernels.make_mesh(robot.ee_mesh.vertices, robot.ee_mesh.faces, self.device)
        dense, _ = trimesh.sample.sample_surface(robot.ee_mesh, config.ee_sample_points, seed=seed)
        hand_pts = np.concatenate([dense, robot.ee_mesh.vertices])
        self._hand_pts = wp.array(hand_pts.astype(np.float32), dtype=wp.vec3, device=self.device)
        self._hand_center = 0.5 * (robot.ee_mesh.bounds[0] + robot.ee_mesh.bounds[1])
        self._hand_radius = float(np.max(np.linalg.norm(robot.ee_mesh.vertices - self._hand_center, axis=1)))
        self._env_vertices = np.asarray(env.mesh.vertices, dtype=np.float64)
        self._out = wp.empty(len(hand_pts), dtype=wp.float32, device=self.device)

    def stats(self) -> dict:
        """Run statistics for result.json (none: no physics here)."""
        return {}

    def close(self) -> None:
        """Nothing to release."""

    def go_home(self) -> None:
        """Every action ends at home here."""

    def gap(self, T_base_ee: np.ndarray) -> float:
        """Signed distance between the true hand and the true object (m, < 0 in penetration):
        hand surface samples against the object mesh, and object vertices near the hand
        against the hand mesh (an object corner pressing on a flat part of the hand)."""
        T_world_ee = se3.compose(self.T_world_base, T_base_ee)
        wp.launch(kernels.points_signed_distance, dim=self._hand_pts.shape[0],
                  inputs=[self._env_mesh.id, wp.transform(*T_world_ee.astype(np.float32)), self._hand_pts, 0.5,
                          self._out], device=self.device)
        d = float(self._out.numpy().min())
        center = se3.transform_points(T_world_ee, self._hand_center)
        near = self._env_vertices[np.linalg.norm(self._env_vertices - center, axis=1) < self._hand_radius + 0.01]
        if len(near):
            T_ee_world = se3.inverse(T_world_ee)
            pts = wp.array(near.astype(np.float32), dtype=wp.vec3, device=self.device)
            out = wp.empty(len(near), dtype=wp.float32, device=self.device)
            wp.launch(kernels.points_signed_distance, dim=len(near),
                      inputs=[self._hand_mesh.id, wp.transform(*T_ee_world.astype(np.float32)), pts, 0.5, out],
                      device=self.device)
            d = min(d, float(out.numpy().min()))
        return d

    def _transit(self, T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray | None:
        """Move the hand from T_from to T_to (base frame; straight line and slerp), stopping at
        the first contact: its pose, or None if the way is free. Steps are re-planned so that no
        point of the hand moves farther than the current gap, but at least 1 mm: grazing past a
        surface costs a bounded number of steps, and a contact is then found at most 1 mm deep."""
        tol = self.config.contact_tol
        lever = self._hand_radius + float(np.linalg.norm(self._hand_center))
        T, arrived = T_from, False
        while True:
            g = self.gap(T)
            if g <= tol:
                return T
            if arrived:
                return None
            path = interpolate_poses(T, T_to, max(g - 0.5 * tol, 1e-3), lever)
            T, arrived = path[1], len(path) == 2

    def _report(self, q: np.ndarray) -> np.ndarray:
        if self.config.encoder_noise > 0:
            return q + self.rng.normal(scale=self.config.encoder_noise, size=q.shape)
        return q.copy()

    def execute(self, cmd: SlideCommand) -> ContactEvents:
        try:
            cmd.check(self.robot.nq)
        except ValueError as exc:
            return ContactEvents(cmd.action, np.zeros((0, self.robot.nq)), np.zeros(0, dtype=np.int32),
                                 Outcome.refused(f"bad command: {exc}"))
        tol = self.config.contact_tol
        n, d = np.asarray(cmd.n_base, dtype=np.float64), np.asarray(cmd.slide_base, dtype=np.float64)
        lead = self.robot.tip_ee if cmd.lead_ee is None else cmd.lead_ee
        pose = lambda p: ee_pose_for_tip(p, cmd.quat_base_ee, lead)  # noqa: E731
        qs: list[np.ndarray] = []
        cs: list[int] = []

        def done(outcome: Outcome) -> ContactEvents:
            q = np.stack([self._report(q) for q in qs]) if qs else np.zeros((0, self.robot.nq))
            return ContactEvents(cmd.action, q, np.asarray(cs, dtype=np.int32), outcome)

        p = np.asarray(cmd.r_base, dtype=np.float64) + cmd.standoff * n
        q = cmd.q_start if cmd.q_start is not None else self.robot.ik(pose(p), None)
        if q is None:
            return done(Outcome.aborted("start pose unreachable"))
        # Each action starts from home and returns there the way it came (so that way back is
        # free). On the way to the start the hand may hit the object where the estimate saw free
        # space: the arm stops at that contact, reports it, and goes back.
        T_start = pose(p)
        hit = None
        way = transit_waypoints(self.robot.T_base_home, T_start, n, cmd.via_base)
        for a, b in zip(way[:-1], way[1:]):
            hit = self._transit(a, b)
            if hit is not None:
                break
        if hit is not None:
            q_hit = self.robot.ik(hit, q)
            if q_hit is not None:
                qs.append(q_hit)
                cs.append(1)
            return done(Outcome.aborted("contact on the way to the start"))
        g = self.gap(T_start)
        # Approach along -n by sphere tracing (moving less than the gap cannot penetrate),
        # checking every centimetre that the arm can still follow.
        travel, max_travel = 0.0, cmd.standoff + cmd.overshoot
        passed: list[tuple[float, np.ndarray]] = []  # (travel, q) along the way down
        reachable = True
        while g > tol and travel < max_travel - 1e-9:
            target = min(max_travel, (np.floor(travel / 0.01 + 1e-9) + 1) * 0.01)
            step = min(g - 0.5 * tol, target - travel)
            p, travel = p - step * n, travel + step
            if travel >= target - 1e-9:
                q_next = self.robot.ik(pose(p), q)
                if q_next is None:
                    reachable = False
                    break
                q = q_next
                passed.append((travel, q))
            g = self.gap(pose(p))
        if g > tol or not reachable:
            # A miss is an observation too: no contact over the last 10 cm of the way down,
            # where the surface was expected.
            last = -np.inf
            for t, q in passed:
                if t >= travel - 0.1 and t - last >= 2.0 * cmd.event_spacing - 1e-9:
                    qs.append(q)
                    cs.append(0)
                    last = t
            return done(Outcome.missed("" if reachable else "approach left the workspace"))
        q = self.robot.ik(pose(p), q)
        if q is None:
            return done(Outcome.aborted("contact pose unreachable"))
        qs.append(q)
        cs.append(1)
        # Slide perpendicular to n, pressing lightly: follow the surface down by at most
        # press_depth, climb out of penetration, stop when contact is lost or at max_slide.
        s, next_event = 0.0, cmd.event_spacing
        while s < cmd.max_slide - 1e-9:
            ds = min(_STEP, cmd.max_slide - s)
            p, s = p + ds * d, s + ds
            dropped = lifted = 0.0
            g = self.gap(pose(p))
            for _ in range(40):
                if g < -tol:
                    lifted += -g + 0.5 * tol
                    p = p + (-g + 0.5 * tol) * n
                elif g > tol and dropped < self.config.press_depth:
                    step = min(g - 0.5 * tol, self.config.press_depth - dropped)
                    dropped += step
                    p = p - step * n
                else:
                    break
                g = self.gap(pose(p))
            if g < -tol or lifted > _MAX_LIFT:
                return done(Outcome.touched())  # blocked by a step or a wall
            in_contact = g <= tol
            if s >= next_event - 1e-9 or not in_contact:
                q = self.robot.ik(pose(p), q)
                if q is None:
                    return done(Outcome.touched())
                qs.append(q)
                cs.append(int(in_contact))
                next_event += cmd.event_spacing
            if not in_contact:
                break
        return done(Outcome.touched())


def make(ctx) -> KinematicTouchSimulator:
    """The registry's factory (`drivers.DRIVERS`)."""
    return KinematicTouchSimulator(ctx.robot, ctx.env, ctx.T_world_base_true, ctx.config.sim, ctx.seed)
