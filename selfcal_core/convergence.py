"""Section VI: Particle Confidence C, Stability S, Consistency V, the adaptive sigma_t rule and
termination after C and S and V held for `consecutive` iterations.

The paper's thresholds are variances; `ConvergenceConfig` states them as standard deviations
(sigma(X) < theta_V  <=>  std < theta_std), which are easier to read in metres and radians."""

from __future__ import annotations

from collections import deque

import numpy as np

from . import se3
from .config import ConvergenceConfig, FilterConfig
from .types import Verdict

__all__ = ["ConvergenceMonitor", "consistency"]


def consistency(d_estimate: np.ndarray, contact: np.ndarray, delta_e: float) -> bool:
    """V (Eq. particle_cons): no contact event predicted more than delta_E away, and no
    no-contact event predicted delta_E deep or deeper, by the estimate."""
    d, c = np.asarray(d_estimate, dtype=np.float64), np.asarray(contact).astype(bool)
    return not (np.any(c & (d > delta_e)) or np.any(~c & (d <= -delta_e)))


class ConvergenceMonitor:
    """The verifier's state: the last h estimates and spreads, the consecutive count, sigma_t."""

    def __init__(self, config: ConvergenceConfig, filter_config: FilterConfig):
        self.config = config
        self.scale_bounds = (filter_config.sigma_scale_min, filter_config.sigma_scale_max)
        self.estimates: deque[np.ndarray] = deque(maxlen=config.window)
        self.stds: deque[np.ndarray] = deque(maxlen=config.window)
        self.sigma_scale = 1.0
        self.consecutive = 0
        self.iteration = 0

    def thresholds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        six = lambda t, r: np.array([t, t, t, r, r, r])  # noqa: E731
        return (six(c.theta_std_trans, c.theta_std_rot), six(c.eps_mean_trans, c.eps_mean_rot),
                six(c.eps_std_trans, c.eps_std_rot))

    def update(self, estimate: np.ndarray, variance: np.ndarray, d_estimate: np.ndarray,
               contact: np.ndarray) -> Verdict:
        """One iteration: estimate X_t (7,), its dimension-wise variance (6,), and d^{E,j} of
        the action's events (J,) with their contact flags."""
        theta, eps_m, eps_v = self.thresholds()
        self.iteration += 1
        std = np.sqrt(np.asarray(variance, dtype=np.float64))
        self.estimates.append(np.asarray(estimate, dtype=np.float64))
        self.stds.append(std)
        confident = bool(np.all(std < theta))
        stable = False
        if len(self.estimates) == self.config.window:
            # ranges in the tangent space at the current estimate, not of absolute Euler angles
            offsets = se3.relative_6vec(self.estimates[-1], np.stack(self.estimates))
            ran_m = offsets.max(axis=0) - offsets.min(axis=0)
            s = np.stack(self.stds)
            ran_v = (s.max(axis=0) if self.config.spread_stability == "range" else s[-1]) - s.min(axis=0)
            stable = bool(np.all(ran_m < eps_m) and np.all(ran_v < eps_v))
        consistent = consistency(d_estimate, contact, self.config.delta_e)
        # Eq. sigma_t: spread out when confident yet contradicted, tighten when stable and consistent.
        if confident and not consistent:
            self.sigma_scale *= self.config.alpha
        elif stable and consistent:
            self.sigma_scale *= self.config.beta
        self.sigma_scale = float(np.clip(self.sigma_scale, *self.scale_bounds))
        self.consecutive = self.consecutive + 1 if (confident and stable and consistent) else 0
        return Verdict(self.iteration, confident, stable, consistent, self.consecutive, self.sigma_scale,
                       self.consecutive >= self.config.consecutive, std)
