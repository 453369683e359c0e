"""Validation touches: with a pose T_world_base held fixed, touch the object at places not touched
yet and compare where the hand met the surface with where the pose puts the surface. The
touches never enter an estimate; they say whether the pose is still right (the object was not
moved, the robot not bumped) on a real arm, where there is no truth to compare with.

A touch's error is the signed distance (m) of the hand at its first contact to the exact mesh
placed by the pose: 0 where the prediction holds, > 0 the surface was met before the pose says
(a gap), < 0 after it. A touch that meets nothing where the pose puts a surface (a miss) fails;
one aborted or refused without a contact (a joint at its limit, an unreachable pose) says
nothing of the pose: it is inconclusive, and another place is touched in its stead.
calibrate.RunControl plans and takes them in (after convergence, and for `selfcal verify`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Check", "Validation", "check_error", "first_contact"]


@dataclass(frozen=True)
class Check:
    action: int
    r_world: np.ndarray  # (3,) m, the planned place on the surface
    outcome: str
    error: float | None  # m, at the first contact; None: no contact (a miss, an abort)
    contacts: int
    candidate: int = -1  # the contact candidate it touched
    T_base_ee: np.ndarray | None = None  # (7,) Gamma(q) at the first contact, where there was one

    @property
    def conclusive(self) -> bool:
        """A contact to measure, or a miss where the pose puts a surface."""
        return self.error is not None or self.outcome.partition(":")[0].strip() == "missed"

    def to_json(self) -> dict:
        return {"action": self.action, "r_world": self.r_world.tolist(), "outcome": self.outcome,
                "error_m": self.error, "contacts": self.contacts, "candidate": self.candidate,
                "conclusive": self.conclusive,
                "T_base_ee_contact": None if self.T_base_ee is None else self.T_base_ee.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Check":
        pose = d.get("T_base_ee_contact")
        return cls(int(d["action"]), np.asarray(d["r_world"], dtype=np.float64), d["outcome"], d["error_m"],
                   int(d["contacts"]), int(d.get("candidate", -1)), None if pose is None else np.asarray(pose))


@dataclass(frozen=True)
class Validation:
    checks: list[Check] = field(default_factory=list)
    tolerance: float = 0.004
    planned: int = 0  # touches asked for; fewer checks: no feasible place left
    earlier: list[Check] = field(default_factory=list)  # failed checks of earlier estimates, run resumed
    # the pose the errors are of: the filter's estimate the checks were planned from, or the
    # refinement of it that the run reports (judged_at)
    estimate: str = "filter"

    def failed(self) -> list[Check]:
        return [c for c in self.checks if c.conclusive and (c.error is None or abs(c.error) > self.tolerance)]

    @property
    def conclusive(self) -> int:
        return sum(c.conclusive for c in self.checks)

    @property
    def passed(self) -> bool:
        return self.conclusive > 0 and not self.failed()

    @property
    def max_abs_error(self) -> float | None:
        """m, the largest prediction error of a touch that made contact."""
        errs = [abs(c.error) for c in self.checks if c.error is not None]
        return max(errs) if errs else None

    def to_json(self) -> dict:
        return {"passed": self.passed, "tolerance_m": self.tolerance, "planned": self.planned,
                "conclusive": self.conclusive,
                "max_abs_error_m": self.max_abs_error, "checks": [c.to_json() for c in self.checks],
                "earlier_failed": [c.to_json() for c in self.earlier], "estimate": self.estimate}

    def judged_at(self, distance_model, T_world_base: np.ndarray, estimate: str) -> "Validation":
        """The same touches, each error the first contact's distance under T_world_base (7,):
        the checks of the filter's estimate applied to its refinement. distance_model: a
        FilterModel in exact mode."""
        checks = [c if c.T_base_ee is None else dataclasses.replace(c, error=check_error(distance_model, T_world_base,
                                                                                          c.T_base_ee))
                  for c in self.checks]
        return dataclasses.replace(self, checks=checks, estimate=estimate)

    @classmethod
    def from_json(cls, d: dict) -> "Validation":
        """A result.json's `validation` back."""
        return cls([Check.from_json(c) for c in d["checks"]], d["tolerance_m"], d["planned"],
                   [Check.from_json(c) for c in d.get("earlier_failed", [])], d.get("estimate", "filter"))


def first_contact(T_base_ee: np.ndarray, contact: np.ndarray) -> np.ndarray | None:
    """Gamma(q_j) (7,) of a touch's first contact event, from its events (J, 7) and c_j (J,);
    None without a contact."""
    hit = np.nonzero(np.asarray(contact))[0]
    return np.asarray(T_base_ee, dtype=np.float64)[hit[0]].copy() if len(hit) else None


def check_error(distance_model, T_world_base: np.ndarray, T_base_ee: np.ndarray | None) -> float | None:
    """The error (m) of one validation touch: the signed distance of the hand at its first
    contact, Gamma(q) (7,), under T_world_base (7,); None without a contact.
    distance_model: a FilterModel in exact mode."""
    if T_base_ee is None:
        return None
    return float(distance_model.distances(T_world_base, np.asarray(T_base_ee).reshape(1, 7))[0, 0])
