"""A local least-squares fit of T_world_base to every event of a run, from the filter's estimate:
contacts should lie on the exact mesh (distance 0), the other events off it (no penetration).
Robust (Cauchy loss) so that a few bad contacts do not pull the pose, and bounded so that it refines
the filter's answer instead of finding another one.

Parameters are the 6-vector delta of T = T_start . delta (se3.relative_6vec's), m and rad."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import se3
from .config import RefineConfig
from .types import record_events

__all__ = ["Refinement", "refine_pose"]

_STEP = 1e-4  # m, rad: finite-difference step of the exact distances (as quality.py)


@dataclass(frozen=True)
class Refinement:
    T_world_base: np.ndarray  # (7,) the refined pose
    T_world_base_start: np.ndarray  # (7,) the filter's, where it started
    shift: np.ndarray  # (6,) delta from the start (m, rad)
    rms_before: float  # m, contacts' residual RMS at the start
    rms_after: float  # m
    iterations: int
    contacts: int
    free_events: int
    at_bound: bool  # the fit stopped at the max_shift box: the start was far, or the data pull apart
    rejected: str = ""  # why the run reports the filter's estimate instead (calibrate.assess_run)

    def to_json(self) -> dict:
        return {"estimate": {"xyz": self.T_world_base[:3].tolist(), "quat_xyzw": self.T_world_base[3:].tolist()},
                "filter_estimate": {"xyz": self.T_world_base_start[:3].tolist(),
                                    "quat_xyzw": self.T_world_base_start[3:].tolist()},
                "shift": self.shift.tolist(), "rms_before_m": self.rms_before, "rms_after_m": self.rms_after,
                "iterations": self.iterations, "contacts": self.contacts, "free_events": self.free_events,
                "at_bound": self.at_bound, "rejected": self.rejected}


def refine_pose(distance_model, T_world_base: np.ndarray, records, config: RefineConfig) -> Refinement:
    """Refine T_world_base (7,) on the events of `records` (ActionRecords with T_base_ee and
    contact). distance_model: a FilterModel in exact mode."""
    from scipy.optimize import least_squares

    T0 = np.asarray(T_world_base, dtype=np.float64)
    G, contact, _ = record_events(records)
    allowance = config.free_penetration

    def residual(d: np.ndarray) -> np.ndarray:
        # contacts: on the surface; free events: not deeper in it than the allowance (0 otherwise)
        return np.where(contact, d, np.minimum(d + allowance, 0.0))

    def poses(delta: np.ndarray) -> np.ndarray:
        """The pose at delta, then at delta +- _STEP along each axis (13, 7)."""
        steps = np.concatenate([np.zeros((1, 6)), np.eye(6) * _STEP, -np.eye(6) * _STEP])
        return se3.compose(T0[None], se3.pose_from_xyz_rpy(delta[None] + steps))

    cache: dict[bytes, np.ndarray] = {}

    def distances(delta: np.ndarray) -> np.ndarray:
        key = delta.tobytes()
        if key not in cache:
            cache.clear()
            # the derivatives move only the point that attains each minimum (away from ties)
            T = poses(delta)
            d, nearest = distance_model.nearest(T[0], G)
            cache[key] = np.concatenate([d, distance_model.point_distances(T[1:], G, nearest[0])])  # (13, J)
        return cache[key]

    def fun(delta):
        return residual(distances(delta)[0])

    def jac(delta):
        d = distances(delta)
        return ((residual(d[1:7]) - residual(d[7:13])) / (2.0 * _STEP)).T  # (J, 6)

    rms = lambda d: float(np.sqrt(np.mean(d[contact] ** 2))) if contact.any() else 0.0  # noqa: E731
    before = rms(distances(np.zeros(6))[0])
    if contact.sum() < 6:  # fewer contacts than unknowns: nothing to fit
        return Refinement(T0, T0, np.zeros(6), before, before, 0, int(contact.sum()), int((~contact).sum()), False)
    bound = np.array([config.max_shift_trans] * 3 + [config.max_shift_rot] * 3)
    sol = least_squares(fun, np.zeros(6), jac=jac, bounds=(-bound, bound), loss="cauchy", f_scale=config.loss_scale,
                        x_scale=np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3]), max_nfev=config.max_iterations,
                        method="trf")
    T = se3.compose(T0, se3.pose_from_xyz_rpy(sol.x))
    after = rms(distance_model.distances(T, G)[0])
    at_bound = bool(np.any(np.abs(sol.x) > 0.999 * bound))
    return Refinement(T, T0, sol.x.copy(), before, after, int(sol.nfev), int(contact.sum()), int((~contact).sum()),
                      at_bound)
