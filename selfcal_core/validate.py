"""Validation touches: with a pose T_world_base held fixed, touch the object at places not touched
yet and compare where the hand met the surface with where the pose puts the surface. The
touches never enter an estimate; they say whether the pose is still right (the object was not
moved, the robot not bumped) on a real arm, where there is no truth to compare with.

A touch's error is the signed distance (m) of the hand at its first contact to the exact mesh
placed by the pose: 0 where the prediction holds, > 0 the surface was met before the pose says
(a gap), < 0 after it. A touch that meets nothing where the pose puts a surface fails."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .calibrate import Planner, Setup, event_poses
from .config import ValidationConfig
from .particle_filter import FilterModel

__all__ = ["Check", "Validation", "validate"]


@dataclass(frozen=True)
class Check:
    action: int
    r_world: np.ndarray  # (3,) m, the planned place on the surface
    outcome: str
    error: float | None  # m, at the first contact; None: no contact (a miss, an abort)
    contacts: int

    def to_json(self) -> dict:
        return {"action": self.action, "r_world": self.r_world.tolist(), "outcome": self.outcome,
                "error_m": self.error, "contacts": self.contacts}


@dataclass(frozen=True)
class Validation:
    checks: list[Check] = field(default_factory=list)
    tolerance: float = 0.004
    planned: int = 0  # touches asked for; fewer checks: no feasible place left

    def failed(self) -> list[Check]:
        return [c for c in self.checks if c.error is None or abs(c.error) > self.tolerance]

    @property
    def passed(self) -> bool:
        return bool(self.checks) and not self.failed()

    def to_json(self) -> dict:
        errs = [abs(c.error) for c in self.checks if c.error is not None]
        return {"passed": self.passed, "tolerance_m": self.tolerance, "planned": self.planned,
                "max_abs_error_m": max(errs) if errs else None, "checks": [c.to_json() for c in self.checks]}


def validate(setup: Setup, driver, T_world_base: np.ndarray, config: ValidationConfig, seed: int, first_action: int,
             touched_world: np.ndarray | None = None, covariance: np.ndarray | None = None,
             progress=None) -> Validation:
    """config.touches touches under T_world_base (7,) with `driver` (a TouchDriver), numbered from
    first_action, at least config.min_distance from touched_world (K, 3) and from each other.
    progress(check), when given, sees each one."""
    planner = Planner(setup, seed + 1000)
    planner.action = first_action - 1
    exact = FilterModel(None, setup.model.cloud, setup.config.filter, "cpu", env=setup.env)
    T = np.asarray(T_world_base, dtype=np.float64)
    away = [np.asarray(touched_world).reshape(-1, 3)] if touched_world is not None else []
    checks = []
    for _ in range(config.touches):
        try:
            cand, cmd = planner.handle(T, covariance, np.concatenate(away) if away else None, config.min_distance)
        except RuntimeError:  # no feasible place left this far from the others
            break
        events = driver.execute(cmd)
        planner.selector.report(cand, events.outcome)
        r = setup.candidates.r[cand]
        away.append(r[None])
        hit = np.nonzero(events.contact)[0]
        error = None
        if len(hit):
            error = float(exact.distances(T, event_poses(setup.robot, events)[hit[:1]])[0, 0])
        check = Check(cmd.action, r, str(events.outcome), error, int(len(hit)))
        checks.append(check)
        if progress:
            progress(check)
    return Validation(checks, config.tolerance, config.touches)
