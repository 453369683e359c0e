"""How far a calibration can be trusted, from what the run itself measured (no ground truth):
the estimate's uncertainty, the residuals of every contact at the estimate against the exact
mesh, and how well the contacts constrain each direction of the pose.

Poses are perturbed as the filter's covariance is defined: T = T_world_base . delta, delta the
6-vector (x, y, z, roll, pitch, yaw) in the frame of the estimate (se3.relative_6vec); metres
and radians throughout."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import se3
from .config import QualityConfig
from .types import record_events

__all__ = ["AXES", "FALSE_CONTACT_M", "Assessment", "Observability", "Residuals", "assess", "describe_direction",
           "information_matrix", "observability", "residuals"]

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
_AXIS_WORDS = ("translation along x", "translation along y", "translation along z", "roll about x",
               "pitch about y", "yaw about z")
# finite-difference step of the distance Jacobian (m, rad): far above float32's 1e-7 m at a
# metre, far below a hand's curvature
_STEP = 1e-4
# In simulation, a contact event this far (m) from the object at the true pose was not a touch of
# it: honest touches sit within 3 mm (the hand's 600 points, the tip's sliding), the false ones
# of the joint-torque source were 2-15 cm off
FALSE_CONTACT_M = 0.005


@dataclass(frozen=True)
class Residuals:
    """Signed distances (m) of the hand at each contact event to the exact mesh, at the estimate:
    0 where the estimate explains the touch, > 0 a gap, < 0 a penetration."""

    distance: np.ndarray  # (C,) float64, m, one per contact event
    action: np.ndarray  # (C,) int, the action of each
    threshold: float  # m, RMS above which the run is flagged

    @property
    def count(self) -> int:
        return len(self.distance)

    @property
    def mean(self) -> float:
        return float(np.mean(self.distance)) if self.count else 0.0

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.distance**2))) if self.count else 0.0

    @property
    def max_abs(self) -> float:
        return float(np.max(np.abs(self.distance))) if self.count else 0.0

    @property
    def ok(self) -> bool:
        return self.rms <= self.threshold

    def worst_actions(self, n: int = 3) -> list[tuple[int, float]]:
        """The n actions with the largest |residual| of their contacts: (action, max |d| m)."""
        worst: dict[int, float] = {}
        for a, d in zip(self.action.tolist(), np.abs(self.distance).tolist()):
            worst[a] = max(worst.get(a, 0.0), d)
        return sorted(worst.items(), key=lambda kv: -kv[1])[:n]

    def to_json(self) -> dict:
        return {"contacts": self.count, "mean_m": self.mean, "rms_m": self.rms, "max_abs_m": self.max_abs,
                "threshold_rms_m": self.threshold, "ok": self.ok,
                "worst_actions": [{"action": a, "max_abs_m": d} for a, d in self.worst_actions()],
                "distance_m": self.distance.tolist(), "action": self.action.tolist()}


@dataclass(frozen=True)
class Observability:
    """The contacts' information matrix at the estimate and its weakest directions. Rotations
    are scaled by `lever` (m, the contacts' RMS distance from the base origin) so that the six
    directions compare in one unit: a rotation of lever * angle moves the contacts as far as a
    translation of that length."""

    information: np.ndarray  # (6, 6) float64, J^T J / sigma_P^2 in (x, y, z, roll, pitch, yaw)
    lever: float  # m
    eigenvalues: np.ndarray  # (6,) ascending, of the scaled information (1/m^2)
    directions: np.ndarray  # (6, 6) columns: unit directions in the scaled tangent space
    max_ratio: float  # a direction weaker than the strongest by more than this is insufficient

    @property
    def ratios(self) -> np.ndarray:
        """(6,) how many times weaker (in standard deviation) each direction is constrained than
        the strongest: sqrt(lambda_max / lambda); inf for an unconstrained one."""
        lam = np.maximum(self.eigenvalues, 0.0)
        with np.errstate(divide="ignore"):
            return np.where(lam > lam[-1] * 1e-12, np.sqrt(lam[-1] / np.where(lam > 0, lam, 1.0)), np.inf)

    @property
    def insufficient(self) -> list[int]:
        """Indices (into eigenvalues) of the directions constrained too weakly."""
        return [k for k, r in enumerate(self.ratios) if r > self.max_ratio]

    @property
    def excited(self) -> bool:
        return not self.insufficient

    def summary(self) -> list[str]:
        """The weak directions in words, weakest first (empty when every direction is constrained)."""
        out = []
        for k in self.insufficient:
            r = self.ratios[k]
            how = "not constrained at all" if not np.isfinite(r) else f"constrained {r:.0f}x weaker than the best"
            out.append(f"{describe_direction(self.directions[:, k])} is {how}")
        return out

    def to_json(self) -> dict:
        return {"information": self.information.tolist(), "lever_m": self.lever,
                "ratios": [float(r) if np.isfinite(r) else None for r in self.ratios],
                "directions": [describe_direction(self.directions[:, k]) for k in range(6)],
                "max_ratio": self.max_ratio, "insufficient_excitation": not self.excited, "weak": self.summary()}


def describe_direction(v: np.ndarray) -> str:
    """A direction of the (scaled) tangent space in words: its largest component, and the
    second when that is more than half as large ("yaw about z", "translation along x with yaw
    about z")."""
    a = np.abs(np.asarray(v, dtype=np.float64))
    first, second = np.argsort(-a)[:2]
    if a[second] > 0.5 * a[first]:
        return f"{_AXIS_WORDS[first]} with {_AXIS_WORDS[second]}"
    return _AXIS_WORDS[first]


def _contacts(records) -> tuple[np.ndarray, np.ndarray]:
    """Gamma(q_j) (C, 7) of the contact events of the records that carry them, and their actions."""
    G, contact, actions = record_events(records)
    return G[contact], actions[contact]


def residuals(distance_model, T_world_base: np.ndarray, records, config: QualityConfig) -> Residuals:
    """Residuals of every contact in `records` (ActionRecords with T_base_ee and contact) at
    T_world_base (7,). distance_model: a FilterModel in exact mode (the mesh, not the SDF)."""
    G, actions = _contacts(records)
    d = distance_model.distances(T_world_base, G)[0] if len(G) else np.zeros(0)
    return Residuals(d, actions, config.residual_rms_max)


def information_matrix(distance_model, T_world_base: np.ndarray, T_base_ee: np.ndarray, sigma_p: float) -> np.ndarray:
    """(6, 6) sum_j g_j g_j^T / sigma_P^2, g_j = d d_j / d delta at delta = 0 (central
    differences of the exact distances at each event's nearest point), over contact events
    Gamma(q_j) (C, 7)."""
    steps = np.concatenate([np.eye(6), -np.eye(6)]) * _STEP
    T = se3.compose(np.asarray(T_world_base, dtype=np.float64)[None], se3.pose_from_xyz_rpy(steps))
    nearest = distance_model.nearest(T_world_base, T_base_ee)[1][0]
    d = distance_model.point_distances(T, T_base_ee, nearest)  # (12, C)
    g = (d[:6] - d[6:]) / (2.0 * _STEP)  # (6, C)
    return g @ g.T / sigma_p**2


def observability(distance_model, T_world_base: np.ndarray, records, sigma_p: float,
                  config: QualityConfig) -> Observability:
    G, _ = _contacts(records)
    info = information_matrix(distance_model, T_world_base, G, sigma_p) if len(G) else np.zeros((6, 6))
    # the contacts' lever arm about the base origin, in the base frame
    tips = G[:, :3]
    lever = float(np.sqrt(np.mean(np.sum(tips**2, axis=1)))) if len(G) else 1.0
    scale = np.array([1.0, 1.0, 1.0, 1.0 / lever, 1.0 / lever, 1.0 / lever])
    lam, vec = np.linalg.eigh(info * np.outer(scale, scale))
    return Observability(info, lever, lam, vec, config.max_weakness)


@dataclass(frozen=True)
class Assessment:
    """What result.json's "quality" holds: the particles' covariance and 1-sigma, the residuals,
    the observability, and the verdict they add up to, all at T_world_base (the filter's
    estimate, or its refinement when one was made)."""

    T_world_base: np.ndarray  # (7,)
    # (6, 6), m and rad, in the tangent space at T_world_base: the contacts' information's inverse
    # at a refined pose under convergence.confidence = "information", else the particles' at the end
    covariance: np.ndarray
    residuals: Residuals
    observability: Observability
    refinement: object = None  # refine.Refinement, when one was made (T_world_base unless rejected)
    # the same contacts at the true pose, where there is one (simulation): for the statistics only
    truth_residuals: Residuals | None = None
    # the run's validation touches judged at T_world_base where that is a refinement (the checks
    # were planned from, and decided the stop on, the filter's estimate)
    validation: object = None

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def warnings(self) -> list[str]:
        out = []
        if not self.residuals.ok:
            out.append(f"contact residuals RMS {100 * self.residuals.rms:.2f} cm exceeds "
                       f"{100 * self.residuals.threshold:.2f} cm: the estimate does not explain the touches")
        if not self.observability.excited:
            out.append("insufficient excitation: " + "; ".join(self.observability.summary()))
        return out

    @property
    def trusted(self) -> bool:
        return not self.warnings

    def to_json(self) -> dict:
        return {"axes": list(AXES), "std": self.std.tolist(), "covariance": self.covariance.tolist(),
                "refined": self.refinement is not None and not self.refinement.rejected,
                "residuals": self.residuals.to_json(), "observability": self.observability.to_json(),
                "trusted": self.trusted, "warnings": self.warnings,
                # in simulation: the contacts' residuals at the true pose, where the simulated
                # hand's touches stand off the model the filter has of it
                **({"truth_residuals": self.truth_residuals.to_json()} if self.truth_residuals is not None else {})}


def assess(distance_model, T_world_base: np.ndarray, covariance: np.ndarray, records, sigma_p: float,
           config: QualityConfig, refinement=None, observed: Observability | None = None) -> Assessment:
    """The Assessment of the estimate T_world_base (7,) with its covariance (6, 6), from the
    run's ActionRecords (those with T_base_ee and contact). distance_model: a FilterModel in
    exact mode. observed: the observability at T_world_base, where the caller has it already."""
    if observed is None:
        observed = observability(distance_model, T_world_base, records, sigma_p, config)
    return Assessment(np.asarray(T_world_base, dtype=np.float64), np.asarray(covariance, dtype=np.float64),
                      residuals(distance_model, T_world_base, records, config), observed, refinement)
