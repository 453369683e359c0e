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
from .sdf import SdfGrid, quantum

__all__ = ["FilterModel", "ParticleFilter", "StepResult", "WeightedSet", "resolve_device"]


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
            field.bricks = wp.array(sdf.bricks, dtype=wp.int32, device=device)
            # (a brick-less grid still needs a non-empty array)
            field.pool = wp.array(sdf.pool.reshape(-1) if sdf.pool.size else np.zeros(1, np.int16), dtype=wp.int16,
                                  device=device)
            field.scale = float(quantum(sdf.truncation))
            field.shape = wp.vec3i(*sdf.shape)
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
            field.bricks = wp.full((1, 1, 1), -1, dtype=wp.int32, device=device)
            field.pool = wp.zeros(1, dtype=wp.int16, device=device)
            field.scale = 0.0
            field.shape = wp.vec3i(2, 2, 2)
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

    def log_likelihoods(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray,
                        anchor: np.ndarray | None = None) -> wp.array:
        """(M, J) float32 log-factors of Eq. weight, on the device. anchor: a T_world_base (7,)
        near the particles (the last estimate) whose SDF samples at the hand's points prune clusters
        and points for all of them; the result is the same with or without it, only faster where
        the particles are close."""
        m, j = particles.shape[0], len(contact)
        out = wp.empty((m, j), dtype=wp.float32, device=self.device)
        gam = _transforms(T_base_ee, self.device)
        con = wp.array(np.asarray(contact, dtype=np.int32), dtype=wp.int32, device=self.device)
        a = kernels.Anchor()
        a.enabled = 0 if anchor is None or not self.config.cull else 1
        a.near = kernels.ANCHOR_NEAR
        a.T_world_base = wp.transform(*np.split(np.asarray(anchor if a.enabled else se3.IDENTITY, np.float32), [3]))
        n, k = (len(self.cloud.points), len(self.cloud.cluster_start)) if a.enabled else (1, 1)
        a.points = wp.zeros((max(j, 1), n), dtype=wp.vec2, device=self.device)
        a.clusters = wp.zeros((max(j, 1), k), dtype=wp.vec2, device=self.device)
        if a.enabled and j:
            wp.launch(kernels.anchor_samples, dim=(j, k), inputs=[a.T_world_base, gam, self.sdf, self.cloud_arrays,
                                                                  a.points, a.clusters], device=self.device)

        def launch(i0: int, i1: int):
            wp.launch(kernels.event_log_likelihood, dim=(j, i1 - i0),
                      inputs=[particles, gam, con, self.sdf, self.cloud_arrays, self.params, a, i0, out],
                      device=self.device)

        kernels.run_split(launch, m, self.device, self.config.threads)
        return out

    def log_weights(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray,
                    anchor: np.ndarray | None = None) -> wp.array:
        """sum_j log-factors per particle, (M,) float32, on the device (anchor: as log_likelihoods)."""
        ll = self.log_likelihoods(particles, T_base_ee, contact, anchor)
        out = wp.empty(particles.shape[0], dtype=wp.float32, device=self.device)
        wp.launch(kernels.sum_log_weights, dim=particles.shape[0], inputs=[ll, 0, out], device=self.device)
        return out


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


class WeightedSet:
    """Statistics of the particles under one stage's weights w_m = exp(lambda (log l_m - max log l)),
    computed where the particles are: chunked float64 sums in a fixed order (the same on every
    run), read back as a few partial sums per chunk. Nothing of size M leaves the device."""

    TEMPERING_GRID = 32  # exponents tried per round; two rounds resolve lambda to remaining / 1024

    def __init__(self, particles: wp.array, logl: wp.array, device: str):
        self.particles, self.logl, self.device = particles, logl, device
        self.m = particles.shape[0]
        # GPU: many short chunks keep the device busy; CPU (one thread per launch): few long ones
        self.chunk = 1024 if wp.get_device(device).is_cpu else 64
        self.chunks = (self.m + self.chunk - 1) // self.chunk
        self._lmax = wp.full(1, -3.0e38, dtype=wp.float32, device=device)
        wp.launch(kernels.array_max, dim=self.chunks, inputs=[logl, self.chunk, self._lmax], device=device)
        self.lam = 1.0
        self._moments: np.ndarray | None = None
        self._totals: np.ndarray | None = None

    @property
    def lmax(self) -> float:
        """max_m log l_m (read from the device)."""
        return float(self._lmax.numpy()[0])

    def _tempering_ess(self, lambdas: np.ndarray) -> np.ndarray:
        lam = wp.array(lambdas, dtype=wp.float64, device=self.device)
        out = wp.empty((self.chunks, 2 * len(lambdas)), dtype=wp.float64, device=self.device)
        wp.launch(kernels.tempering_sums, dim=(self.chunks, len(lambdas)),
                  inputs=[self.logl, self._lmax, lam, self.chunk, out], device=self.device)
        s = out.numpy().sum(axis=0)
        return s[: len(lambdas)] ** 2 / s[len(lambdas):]

    def temper(self, remaining: float, min_ess: float) -> float:
        """Set and return the largest lambda <= remaining (to remaining / 1024) whose weights
        keep ESS >= min_ess; at least 1e-3 remaining."""
        self.set_exponent(remaining)
        if self.ess >= min_ess:  # the usual case once the particles are near: no search
            return self.lam
        lo, hi = 0.0, remaining
        for _ in range(2):
            grid = lo + (hi - lo) * np.arange(1, self.TEMPERING_GRID + 1) / self.TEMPERING_GRID
            ok = self._tempering_ess(grid) >= min_ess
            # the ESS falls as lambda grows: the exponents that pass lead the grid
            k = len(ok) if ok.all() else int(np.argmin(ok))
            if k == len(ok):
                lo = hi
                break
            lo, hi = (grid[k - 1] if k else lo), grid[k]
        self.set_exponent(max(lo, 1e-3 * remaining))
        return self.lam

    def set_exponent(self, lam: float) -> None:
        self.lam, self._moments, self._totals = float(lam), None, None

    def _launch_sums(self, kernel, width: int, extra: list) -> wp.array:
        out = wp.empty((self.chunks, width), dtype=wp.float64, device=self.device)
        wp.launch(kernel, dim=self.chunks,
                  inputs=[self.particles, self.logl, self._lmax, wp.float64(self.lam), *extra, self.chunk, out],
                  device=self.device)
        return out

    @property
    def moments(self) -> np.ndarray:
        """(chunks, 21) partial sums of w, w^2, w t, w q q^T (kernels.moment_sums)."""
        if self._moments is None:
            self._moments = self._launch_sums(kernels.moment_sums, 21, []).numpy()
        return self._moments

    @property
    def totals(self) -> np.ndarray:
        """(21,) the moments summed over the chunks."""
        if self._totals is None:
            self._totals = self.moments.sum(axis=0)
        return self._totals

    @property
    def ess(self) -> float:
        s = self.totals
        return float(s[0] ** 2 / s[1])

    def mean(self) -> np.ndarray:
        """The weighted mean pose (7,), as se3.weighted_mean."""
        s = self.totals
        t = s[2:5] / s[0]
        _, vecs = np.linalg.eigh(s[5:].reshape(4, 4) / s[0])
        q = vecs[:, -1]
        return se3.pose(t, q if q[3] >= 0 else -q)

    def covariance(self, mean: np.ndarray) -> np.ndarray:
        """(6, 6) weighted covariance of the 6-vectors about `mean` (m, rad), as se3.tangent_covariance."""
        inv = se3.inverse(mean).astype(np.float32)
        s = self._launch_sums(kernels.tangent_sums, 42, [wp.transform(inv[:3], inv[3:])]).numpy().sum(axis=0)
        total = self.moments[:, 0].sum()
        ev = s[:6] / total
        return s[6:].reshape(6, 6) / total - np.outer(ev, ev)

    def resample(self, rng: np.random.Generator) -> wp.array:
        """M particles by low-variance resampling (one uniform draw from rng)."""
        w = self.moments[:, 0]
        offsets = wp.array(np.concatenate([[0.0], np.cumsum(w)[:-1]]), dtype=wp.float64, device=self.device)
        cdf = wp.empty(self.m, dtype=wp.float64, device=self.device)
        wp.launch(kernels.weight_cdf, dim=self.chunks,
                  inputs=[self.logl, self._lmax, wp.float64(self.lam), offsets, self.chunk, cdf], device=self.device)
        out = wp.empty_like(self.particles)
        wp.launch(kernels.systematic_resample, dim=self.m,
                  inputs=[self.particles, cdf, wp.float64(rng.uniform()), out], device=self.device)
        return out


class ParticleFilter:
    """M hypotheses of T_world_base. Same seed and device => the same particles."""

    def __init__(self, model: FilterModel, seed: int):
        self.model = model
        self.device = model.device
        self.rng = np.random.default_rng(seed)
        self.particles: wp.array | None = None
        self.estimate: np.ndarray | None = None  # the last step's, or the initial guess: the weights' anchor
        self.iteration = 0
        m = model.config.particles
        # Regularized-PF kernel bandwidth (Musso et al. 2001) for d = 6: h = A M^(-1/(d+4)).
        self.bandwidth = (4.0 / 8.0) ** 0.1 * m ** (-0.1)

    def initialize(self, T_world_base_guess: np.ndarray, half_width_trans: float, half_width_rot: float) -> None:
        """Particles uniform in U(+-e) per axis of the 6-vector about the initial guess X_0."""
        m = self.model.config.particles
        u = self.rng.uniform(-1.0, 1.0, size=(m, 6)) * np.array([half_width_trans] * 3 + [half_width_rot] * 3)
        self.set_particles(se3.compose(np.asarray(T_world_base_guess), se3.pose_from_xyz_rpy(u)))
        self.estimate = np.asarray(T_world_base_guess, dtype=np.float64)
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
        remaining, stages, anchor = 1.0, 0, self.estimate
        while True:
            stages += 1
            logl = (self.model.log_weights(particles, T_base_ee, contact, anchor) if len(contact)
                    else wp.zeros(m, dtype=wp.float32, device=self.device))
            ws = WeightedSet(particles, logl, self.device)
            if stages >= cfg.max_stages or cfg.min_ess_fraction <= 0.0:
                ws.set_exponent(remaining)
            else:
                ws.temper(remaining, cfg.min_ess_fraction * m)
            remaining -= ws.lam
            if remaining <= 1e-9:
                break
            anchor = ws.mean()
            std = np.sqrt(np.diag(ws.covariance(anchor)))
            particles = self._perturb(ws.resample(self.rng), self.bandwidth * std[:3].mean(),
                                      self.bandwidth * std[3:].mean())
        estimate = ws.mean()
        covariance = ws.covariance(estimate)
        self.particles, self.estimate = ws.resample(self.rng), estimate
        return StepResult(estimate, covariance, ws.ess, ws.lam * ws.lmax, stages)


