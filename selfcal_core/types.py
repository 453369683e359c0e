"""The types that cross the layers: what the planner commands (SlideCommand), what an arm
streams (RobotState), what an action observed (ContactEvents with its Outcome), what the verifier
concludes (Verdict) and what one iteration of Alg. 1 did (ActionRecord). Plain data, numpy only:
the drivers, the wire codec, the services and replay all speak these."""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["COMMAND_LIMITS", "TRANSIT_BACKOFF", "ActionEvents", "ActionRecord", "ContactEvents", "Outcome", "OutcomeKind", "RobotState", "SlideCommand",
           "STATE_QUANTA", "Verdict", "quantize_state", "record_events"]

# The hand travels between actions via the home pose and a point this far behind the start
# along n (m), so that it comes to the start from free space.
TRANSIT_BACKOFF = 0.1


class OutcomeKind(enum.Enum):
    """How an action ended: TOUCHED (contact, then the slide), MISSED (no contact along the
    approach), ABORTED (stopped while moving: a collision, a limit, a stop request), REFUSED (never
    started: the command cannot be executed safely)."""

    TOUCHED = "touched"
    MISSED = "missed"
    ABORTED = "aborted"
    REFUSED = "refused"


@dataclass(frozen=True)
class Outcome:
    """An action's end and, for all but a plain touch, why. `str()` is the wire's and the
    progress line's form, "kind" or "kind: reason"; `parse` reads it back."""

    kind: OutcomeKind
    reason: str = ""

    def __str__(self) -> str:
        return self.kind.value + (f": {self.reason}" if self.reason else "")

    @classmethod
    def parse(cls, text: str) -> "Outcome":
        """From "kind" or "kind: reason"; ValueError names the text when the kind is unknown."""
        head, sep, reason = text.partition(":")
        try:
            kind = OutcomeKind(head.strip())
        except ValueError:
            kinds = ", ".join(k.value for k in OutcomeKind)
            raise ValueError(f"action outcome {text!r}: expected one of {kinds}, optionally ': reason'") from None
        return cls(kind, reason.strip() if sep else "")

    @classmethod
    def touched(cls) -> "Outcome":
        return cls(OutcomeKind.TOUCHED)

    @classmethod
    def missed(cls, reason: str = "") -> "Outcome":
        return cls(OutcomeKind.MISSED, reason)

    @classmethod
    def aborted(cls, reason: str) -> "Outcome":
        return cls(OutcomeKind.ABORTED, reason)

    @classmethod
    def refused(cls, reason: str) -> "Outcome":
        return cls(OutcomeKind.REFUSED, reason)

    @property
    def failed(self) -> bool:
        """Aborted or refused: the place looked free or reachable under the estimate and was not."""
        return self.kind in (OutcomeKind.ABORTED, OutcomeKind.REFUSED)


@dataclass(frozen=True)
class SlideCommand:
    """A sliding action in the base frame, as the planner sends it to the driver.

    r_base: (3,) reference contact, n_base: (3,) its normal, slide_base: (3,) unit slide
    direction perpendicular to n, quat_base_ee: (4,) hand orientation (xyzw) for the whole
    action; standoff, overshoot, max_slide, event_spacing in metres. The hand goes from home
    through the poses via_base (K, 7) to the start (`actions.transit_waypoints`); slow_distance
    (m): the last stretch of that way, which comes near the estimated object and so goes at the
    driver's near speed. An arm that waits at the start of action hop_from (where it stays after
    a touch or a miss, until the next command or `mujoco.park_timeout`) goes straight from there
    through the poses hop_via_base (K, 7), its last hop_slow_distance (m) slowly
    (`actions.plan_hop`); else home first. The way home is always the one from home. slow_slide
    (m): the slide's last stretch, where the estimate's uncertainty may put something beside the
    face in the hand's way, at the driver's slide_near_speed (`actions.slide_slow_stretch`)."""

    action: int
    r_base: np.ndarray
    n_base: np.ndarray
    slide_base: np.ndarray
    quat_base_ee: np.ndarray
    standoff: float
    overshoot: float
    max_slide: float
    event_spacing: float
    q_start: np.ndarray | None = None  # IK solution of the approach start, a hint for the driver
    slow_distance: float = TRANSIT_BACKOFF
    via_base: np.ndarray | None = None  # None: the point TRANSIT_BACKOFF behind the start
    # the hand point (ee frame, m) that r, the standoff and the overshoot refer to: the one that
    # leads along -n (a tilted hand leads with a finger's edge); None: the robot's tip
    lead_ee: np.ndarray | None = None
    # a validation touch of the final estimate (validate.py): its events never enter the filter
    validation: bool = False
    hop_from: int = 0  # 0: no hop
    hop_via_base: np.ndarray | None = None
    hop_slow_distance: float = TRANSIT_BACKOFF
    slow_slide: float = 0.0

    def check(self, nq: int | None = None) -> None:
        """Refuse, before any motion, what no arm should execute: a value that is not finite,
        a direction or quaternion that is not of unit length, a slide not across the normal, a
        distance out of COMMAND_LIMITS (m). ValueError names the field and its value."""
        vectors = {"r_base": (self.r_base, 3), "n_base": (self.n_base, 3), "slide_base": (self.slide_base, 3),
                   "quat_base_ee": (self.quat_base_ee, 4)}
        if self.lead_ee is not None:
            vectors["lead_ee"] = (self.lead_ee, 3)
        if self.q_start is not None:
            vectors["q_start"] = (self.q_start, nq or len(np.ravel(self.q_start)))
        for name in ("via_base", "hop_via_base"):
            if getattr(self, name) is not None:
                v = np.ravel(getattr(self, name))
                vectors[name] = (v, 7 * (len(v) // 7 or 1))
        for name, (v, n) in vectors.items():
            a = np.asarray(v, dtype=np.float64).ravel()
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ValueError(f"SlideCommand.{name} = {a.tolist()}: expected {n} finite numbers")
        for name in ("n_base", "slide_base", "quat_base_ee"):
            norm = float(np.linalg.norm(getattr(self, name)))
            if abs(norm - 1.0) > 1e-3:
                raise ValueError(f"SlideCommand.{name} has length {norm:.6g}: expected a unit vector")
        for name in ("via_base", "hop_via_base"):
            if getattr(self, name) is not None:
                q = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 7)[:, 3:]
                if np.any(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-3):
                    raise ValueError(f"SlideCommand.{name}: expected unit quaternions (x, y, z, qx, qy, qz, qw) poses")
        if abs(float(np.dot(self.n_base, self.slide_base))) > 1e-3:
            raise ValueError("SlideCommand.slide_base is not perpendicular to n_base")
        for name, (lo, hi) in COMMAND_LIMITS.items():
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"SlideCommand.{name} = {v!r}: expected {lo:g} to {hi:g} m")
        for name, v, limit in (("r_base", self.r_base, 3.0), ("lead_ee", self.lead_ee, 0.5)):
            if v is not None and float(np.linalg.norm(v)) > limit:
                raise ValueError(f"SlideCommand.{name} is {float(np.linalg.norm(v)):.3g} m from its origin: "
                                 f"expected under {limit:g} m")
        if not (isinstance(self.action, (int, np.integer)) and self.action >= 1):
            raise ValueError(f"SlideCommand.action = {self.action!r}: expected an integer >= 1")
        if not (isinstance(self.hop_from, (int, np.integer)) and 0 <= self.hop_from < self.action):
            raise ValueError(f"SlideCommand.hop_from = {self.hop_from!r}: expected 0 or an earlier action")
        if self.hop_from and self.hop_via_base is None:
            raise ValueError("SlideCommand.hop_via_base: a hop needs its via poses")
        if not (isinstance(self.slow_slide, (int, float, np.floating)) and 0.0 <= self.slow_slide <= self.max_slide):
            raise ValueError(f"SlideCommand.slow_slide = {self.slow_slide!r}: expected 0 to max_slide "
                             f"({self.max_slide:g}) m")


# what a SlideCommand's distances may be (m): wider than any plan, narrow enough that a forged or
# corrupted command cannot ask for a runaway motion (event_spacing: the events of a slide;
# slow_distance: all of a transit that goes around the object, 2.2 m seen)
COMMAND_LIMITS = {"standoff": (1e-3, 0.5), "overshoot": (1e-3, 0.5), "max_slide": (1e-3, 1.0),
                  "event_spacing": (1e-3, 0.5), "slow_distance": (1e-3, 5.0),
                  "hop_slow_distance": (1e-3, 5.0)}


@dataclass(frozen=True)
class RobotState:
    """One sample of the raw stream. stamp: s. q, dq: (nq,) rad, rad/s (encoders). tau: (nq,)
    N m, measured joint torques. wrench_ee: (6,) force (N) then torque (N m) that the load below
    the wrist sensor exerts on it, in the ee frame: in free space, the hand's weight."""

    stamp: float
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    wrench_ee: np.ndarray


# The resolution a sample is kept at, per field (the unit of its integer form on the wire): finer
# than any arm's sensors resolve or their noise (1 urad is 1 um at a metre's reach; joint torque
# sensors are noisy to ~0.05 N m; a wrist F/T sensor resolves 0.03-0.1 N), coarse enough that a
# 1 kHz stream packs into ~23 B a sample. wrench_ee: force, then torque.
STATE_QUANTA = {"stamp": 1e-9, "q": 1e-6, "dq": 1e-4, "tau": 1e-2, "wrench_ee": (1e-2,) * 3 + (1e-3,) * 3}


def quantize_state(s: RobotState) -> RobotState:
    """The sample at STATE_QUANTA: what every reader of the stream sees (the driver's own
    detector, the contact service after the wire, replay), the same bits in all of them."""
    n = len(s.q)
    units = _quanta(n)
    x = np.concatenate((s.q, s.dq, s.tau, s.wrench_ee))
    x = np.round(x / units) * units  # the wire's integer times its unit: the same float
    return RobotState(round(s.stamp / STATE_QUANTA["stamp"]) * STATE_QUANTA["stamp"], x[:n], x[n:2 * n],
                      x[2 * n:3 * n], x[3 * n:])


@functools.cache
def _quanta(nq: int) -> np.ndarray:
    """(3 nq + 6,) the units of q, dq, tau and wrench_ee side by side (a 1 kHz loop calls this)."""
    return np.concatenate([np.full(nq, STATE_QUANTA[f]) for f in ("q", "dq", "tau")] + [STATE_QUANTA["wrench_ee"]])
@dataclass(frozen=True)
class ContactEvents:
    """Z_t of one action: q (J, nq) float64 rad and contact (J,) int32 in {0, 1}, and how the
    action ended."""

    action: int
    q: np.ndarray
    contact: np.ndarray
    outcome: Outcome

    @property
    def count(self) -> int:
        return len(self.contact)


@dataclass(frozen=True)
class Verdict:
    """confident, stable, consistent: C, S, V at this iteration. consecutive: how many
    iterations in a row met all three. sigma_scale: the factor on sigma_0 for the next motion
    update. terminate: consecutive reached the configured count."""

    iteration: int
    confident: bool
    stable: bool
    consistent: bool
    consecutive: int
    sigma_scale: float
    terminate: bool
    std: np.ndarray  # (6,) m and rad, sqrt of the dimension-wise variance


@dataclass
class ActionRecord:
    """What one iteration did and concluded (for progress, result.json and plots). estimate:
    (7,) T_world_base after the update; wall_time_s from the command to the verdict. T_base_ee
    (J, 7) and contact (J,) bool: the events' Gamma(q_j) and c_j; covariance (6, 6): the
    particles' after the update (m, rad) -- what the result's quality is assessed from."""

    action: int
    candidate: int
    outcome: Outcome
    events: int
    contacts: int
    sigma_scale: float
    verdict: Verdict
    estimate: np.ndarray
    ess: float
    wall_time_s: float
    stages: int = 1
    translation_error_m: float | None = None
    rotation_error_rad: float | None = None
    T_base_ee: np.ndarray | None = None
    contact: np.ndarray | None = None
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class ActionEvents:
    """One action's events as the quality and the refinement read them (as ActionRecords carry
    them): Gamma(q_j) (J, 7) and c_j (J,) bool."""

    action: int
    T_base_ee: np.ndarray
    contact: np.ndarray


def record_events(records) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every event of the ActionRecords that carry them: Gamma(q_j) (N, 7), c_j (N,) bool and
    the action of each (N,) int -- what the quality and the refinement are computed from."""
    G, c, actions = [], [], []
    for r in records:
        if r.T_base_ee is None or r.contact is None:
            continue
        G.append(np.asarray(r.T_base_ee, dtype=np.float64).reshape(-1, 7))
        c.append(np.asarray(r.contact, dtype=bool))
        actions.append(np.full(len(c[-1]), r.action))
    if not G:
        return np.zeros((0, 7)), np.zeros(0, dtype=bool), np.zeros(0, dtype=int)
    return np.concatenate(G), np.concatenate(c), np.concatenate(actions)
