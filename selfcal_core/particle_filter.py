"""The particle filter of Alg. 1: particles X^m = T_world_base hypotheses on a warp device;
motion model, weights (Eq. weight, in log space), normalization, low-variance resampling and
the weighted-mean estimate (Eq. expect).

Fixed data (SDF, end-effector cloud, parameters) lives in `FilterModel`; the changing state
(particles, RNG, iteration) in `ParticleFilter`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import kernels, se3
from .cloud import EndEffectorCloud
from .config import FilterConfig
from .sdf import SdfGrid

__all__ = ["FilterModel", "ParticleFilter", "StepResult", "resolve_device"]


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when warp sees a GPU, else 'cpu'; other names are checked."""
    wp.init()
    if device == "auto":
        return "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    if device.startswith("cuda") and wp.get_cuda_device_count() == 0:
        raise ValueError(f"device {device!r}: warp sees no CUDA device on this machine (use --device cpu)")
    wp.get_device(device)  # raises on unknown names
    return device


def _transforms(T: np.ndarray, device: str) -> wp.array:
    return wp.array(np.ascontiguousarray(np.asarray(T, dtype=np.float32).reshape(-1, 7)), dtype=wp.transform,
                    device=device)


class FilterModel:
    """What does not change during a run, uploaded once: Phi_O (grid, or the mesh in exact mode),
    P^e and its clusters, the likelihood parameters."""

    def __init__(self, sdf: SdfGrid | None, cloud: EndEffectorCloud, config: FilterConfig, device: str,
                 env=None):
        """env: an Environment (its mesh), needed only for exact distances (sdf=None)."""
        self.config, self.device, self.cloud = config, device, cloud
        field = kernels.SdfField()
        if sdf is not None:
            field.values = wp.array(sdf.values, dtype=wp.float32, device=device)
            field.origin = wp.vec3(*sdf.origin.astype(np.float32))
            field.resolution = float(sdf.resolution)
            field.inv_resolution = 1.0 / float(sdf.resolution)
            field.lipschitz = math.sqrt(3.0)
            # node values are exact to the int16 step and float32 rounding: 1e-5 covers both
            field.slack = 2.0 * math.sqrt(3.0) * float(sdf.resolution) + 1e-5
            field.exact = 0
            field.mesh = wp.uint64(0)
        else:
            if env is None:
                raise ValueError("FilterModel needs an SDF grid, or the environment for exact distances")
            self._mesh = kernels.make_mesh(env.mesh.vertices, env.mesh.faces, device)
            field.values = wp.zeros((2, 2, 2), dtype=wp.float32, device=device)
            field.origin = wp.vec3(0.0, 0.0, 0.0)
            field.resolution = field.inv_resolution = 1.0
            field.lipschitz, field.slack, field.exact = 1.0, 1e-5, 1
            field.mesh = self._mesh.id
        self.sdf = field
        c = kernels.CloudArrays()
        c.points = wp.array(cloud.points, dtype=wp.vec3, device=device)
        c.cluster_start = wp.array(cloud.cluster_start, dtype=wp.int32, device=device)
        c.cluster_count = wp.array(cloud.cluster_count, dtype=wp.int32, device=device)
        c.cluster_center = wp.array(cloud.cluster_center, dtype=wp.vec3, device=device)
        c.cluster_radius = wp.array(cloud.cluster_radius, dtype=wp.float32, device=device)
        c.center = wp.vec3(*cloud.center)
        c.radius = float(cloud.radius)
        self.cloud_arrays = c
        p = kernels.LikelihoodParams()
        p.inv_two_sigma2 = 1.0 / (2.0 * config.sigma_p**2)
        p.log_norm = -math.log(math.sqrt(2.0 * math.pi) * config.sigma_p)
        p.delta_p = config.delta_p
        p.log_epsilon = math.log(config.epsilon)
        p.far_contact = config.far_contact
        p.cull = 1 if config.cull else 0
        self.params = p

    def distances(self, T_world_base: np.ndarray, T_base_ee: np.ndarray) -> np.ndarray:
        """d[k, j] = min_l Phi(T_world_base[k] Gamma_j p_l), (K, J) float64, m -- every point."""
        T_world_base = np.asarray(T_world_base).reshape(-1, 7)
        T_base_ee = np.asarray(T_base_ee).reshape(-1, 7)
        out = wp.empty((len(T_world_base), len(T_base_ee)), dtype=wp.float32, device=self.device)
        if out.size:
            wp.launch(kernels.event_distances, dim=out.shape,
                      inputs=[_transforms(T_world_base, self.device), _transforms(T_base_ee, self.device), self.sdf,
                              self.cloud_arrays, out], device=self.device)
        return out.numpy().astype(np.float64)

    def log_likelihoods(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray) -> wp.array:
        """(M, J) float32 log-factors of Eq. weight, on the device."""
        m, j = particles.shape[0], len(contact)
        out = wp.empty((m, j), dtype=wp.float32, device=self.device)
        gam = _transforms(T_base_ee, self.device)
        con = wp.array(np.asarray(contact, dtype=np.int32), dtype=wp.int32, device=self.device)

        def launch(a: int, b: int):
            wp.launch(kernels.event_log_likelihood, dim=(b - a, j),
                      inputs=[particles, gam, con, self.sdf, self.cloud_arrays, self.params, a, out],
                      device=self.device)

        kernels.run_split(launch, m, self.device, self.config.threads)
        return out

    def log_weights(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray) -> np.ndarray:
        """sum_j log-factors per particle, (M,) float64."""
        ll = self.log_likelihoods(particles, T_base_ee, contact)
        out = wp.empty(particles.shape[0], dtype=wp.float32, device=self.device)
        wp.launch(kernels.sum_log_weights, dim=particles.shape[0], inputs=[ll, 0, out], device=self.device)
        return out.numpy().astype(np.float64)


@dataclass(frozen=True)
class StepResult:
    """One filter update. estimate: T_world_base (7,); covariance: (6, 6) of the particles'
    6-vectors about the estimate (m, rad), its diagonal `variance`; ess: effective sample size
    of the last stage's weights before resampling; stages: likelihood evaluations the update
    needed (progressive correction)."""

    estimate: np.ndarray
    covariance: np.ndarray
    ess: float
    max_log_weight: float
    stages: int = 1

    @property
    def variance(self) -> np.ndarray:
        return np.diag(self.covariance).copy()


def _ess(logw: np.ndarray) -> float:
    w = np.exp(logw - logw.max())
    return float(w.sum() ** 2 / np.sum(w**2))


def tempering_exponent(logl: np.ndarray, remaining: float, min_ess: float) -> float:
    """The largest lambda <= remaining whose weights exp(lambda logl) keep ESS >= min_ess."""
    if _ess(remaining * logl) >= min_ess:
        return remaining
    lo, hi = 0.0, remaining
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _ess(mid * logl) >= min_ess else (lo, mid)
    return max(lo, 1e-3 * remaining)


class ParticleFilter:
    """M hypotheses of T_world_base. Same seed and device => the same particles."""

    def __init__(self, model: FilterModel, seed: int):
        self.model = model
        self.device = model.device
        self.rng = np.random.default_rng(seed)
        self.particles: wp.array | None = None
        self.iteration = 0
        m = model.config.particles
        # Regularized-PF kernel bandwidth (Musso et al. 2001) for d = 6: h = A M^(-1/(d+4)).
        self.bandwidth = (4.0 / 8.0) ** 0.1 * m ** (-0.1)

    def initialize(self, T_world_base_guess: np.ndarray, half_width_trans: float, half_width_rot: float) -> None:
        """Particles uniform in U(+-e) per axis of the 6-vector about the initial guess X_0."""
        m = self.model.config.particles
        u = self.rng.uniform(-1.0, 1.0, size=(m, 6)) * np.array([half_width_trans] * 3 + [half_width_rot] * 3)
        self.set_particles(se3.compose(np.asarray(T_world_base_guess), se3.pose_from_xyz_rpy(u)))
        self.iteration = 0

    def set_particles(self, T_world_base: np.ndarray) -> None:
        self.particles = _transforms(T_world_base, self.device)

    def particles_numpy(self) -> np.ndarray:
        return self.particles.numpy().astype(np.float64)

    def _perturb(self, particles: wp.array, sigma_trans: float, sigma_rot: float) -> wp.array:
        moved = wp.empty_like(particles)
        wp.launch(kernels.perturb_particles, dim=particles.shape[0],
                  inputs=[particles, int(self.rng.integers(0, 2**31 - 1)), float(sigma_trans), float(sigma_rot),
                          moved], device=self.device)
        return moved

    def step(self, T_base_ee: np.ndarray, contact: np.ndarray, sigma_trans: float, sigma_rot: float) -> StepResult:
        """Motion model with (sigma_trans, sigma_rot), weights from the events (Gamma(q_j), c_j),
        normalize, estimate, low-variance resampling.

        Progressive correction (Musso, Oudjane & Le Gland 2001): when the action's likelihood
        would leave fewer than min_ess_fraction * M effective particles, it is applied in
        stages lambda_1 + lambda_2 + ... = 1, each followed by resampling and a regularization
        kernel scaled to the current spread, so that the particles move towards the posterior
        instead of collapsing onto the few that happened to be closest."""
        cfg = self.model.config
        self.iteration += 1
        particles = self._perturb(self.particles, sigma_trans, sigma_rot)
        contact = np.asarray(contact, dtype=np.int32).reshape(-1)
        m = particles.shape[0]
        remaining, stages = 1.0, 0
        while True:
            stages += 1
            logl = self.model.log_weights(particles, T_base_ee, contact) if len(contact) else np.zeros(m)
            last = stages >= cfg.max_stages or cfg.min_ess_fraction <= 0.0
            lam = remaining if last else tempering_exponent(logl, remaining, cfg.min_ess_fraction * m)
            logw = lam * logl
            w = np.exp(logw - logw.max())
            w /= w.sum()
            host = particles.numpy().astype(np.float64)
            remaining -= lam
            if remaining <= 1e-9:
                break
            mean = se3.weighted_mean(host, w)
            std = np.sqrt(se3.tangent_variance(host, w, mean))
            resampled = _transforms(host[low_variance_resample(w, self.rng)], self.device)
            particles = self._perturb(resampled, self.bandwidth * std[:3].mean(), self.bandwidth * std[3:].mean())
        estimate = se3.weighted_mean(host, w)
        covariance = se3.tangent_covariance(host, w, estimate)
        self.particles = _transforms(host[low_variance_resample(w, self.rng)], self.device)
        return StepResult(estimate, covariance, _ess(logw), float(logw.max()), stages)


def low_variance_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: M indices drawn with one random offset (Probabilistic Robotics,
    Table 4.4): each particle is kept floor(M w) or ceil(M w) times."""
    m = len(weights)
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    u = (rng.uniform() + np.arange(m)) / m
    return np.minimum(np.searchsorted(cdf, u, side="right"), m - 1)
