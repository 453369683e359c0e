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
from warp.utils import radix_sort_pairs

from . import kernels, se3
from .cloud import EndEffectorCloud
from .config import FilterConfig
from .sdf import SdfGrid, quantum

__all__ = ["FilterModel", "ParticleFilter", "StepBuffers", "StepResult", "WeightedSet", "WeightsPlan",
           "resolve_device"]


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
            # (a brick-less grid still needs non-empty arrays)
            field.pool = wp.array(sdf.pool.reshape(-1) if sdf.pool.size else np.zeros(1, np.uint8), dtype=wp.uint8,
                                  device=device)
            field.header = wp.array(sdf.header if sdf.header.size else np.zeros(1, np.int32), dtype=wp.int32,
                                    device=device)
            field.scale = float(quantum(sdf.truncation))
            field.shape = wp.vec3i(*sdf.shape)
            field.origin = wp.vec3(*sdf.origin.astype(np.float32))
            field.resolution = float(sdf.resolution)
            field.inv_resolution = 1.0 / float(sdf.resolution)
            # the bounds of kernels.py's culling, with the nodes' quantization error; 1e-5 m and
            # 1e-5 relative cover float32 rounding
            e = sdf.node_error
            field.lipschitz = math.sqrt(3.0) * (1.0 + 2.0 * e / sdf.resolution) * (1.0 + 1e-5)
            field.slack = 2.0 * (math.sqrt(3.0) * float(sdf.resolution) + e) + 1e-5
            # (float32 trilinear weights may land a sample a few ulps off the nodes' -truncation)
            field.floor = -float(sdf.truncation) * (1.0 - 1e-6)
            field.exact = 0
            field.mesh = wp.uint64(0)
            lo, hi = sdf.origin, sdf.origin + (np.asarray(sdf.shape) - 1) * sdf.resolution
        else:
            if env is None:
                raise ValueError("FilterModel needs an SDF grid, or the environment for exact distances")
            self._mesh = kernels.make_mesh(env.mesh.vertices, env.mesh.faces, device)
            field.bricks = wp.full((1, 1, 1), -1, dtype=wp.int32, device=device)
            field.pool = wp.zeros(1, dtype=wp.uint8, device=device)
            field.header = wp.zeros(1, dtype=wp.int32, device=device)
            field.scale = 0.0
            field.shape = wp.vec3i(2, 2, 2)
            field.origin = wp.vec3(0.0, 0.0, 0.0)
            field.resolution = field.inv_resolution = 1.0
            field.lipschitz, field.slack, field.exact = 1.0, 1e-5, 1
            field.floor = -1.0e30
            field.mesh = self._mesh.id
            lo, hi = env.mesh.bounds
        self.sdf = field
        # the box of `kernels.hand_order_keys`: the object's, in 1024 cells along its longest side
        self.order_origin = wp.vec3(*np.asarray(lo, dtype=np.float32))
        self.order_inv_cell = float(1024.0 / max(float(np.max(np.asarray(hi) - np.asarray(lo))), 1e-6))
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
        return self.nearest(T_world_base, T_base_ee)[0]

    def nearest(self, T_world_base: np.ndarray, T_base_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distances as above, the index l into cloud.points that attains each) -- (K, J) float64
        m, (K, J) int32."""
        T_world_base = np.asarray(T_world_base).reshape(-1, 7)
        T_base_ee = np.asarray(T_base_ee).reshape(-1, 7)
        shape = (len(T_world_base), len(T_base_ee))
        out = wp.empty(shape, dtype=wp.float32, device=self.device)
        index = wp.empty(shape, dtype=wp.int32, device=self.device)
        if out.size:
            wp.launch(kernels.event_distances, dim=shape,
                      inputs=[_transforms(T_world_base, self.device), _transforms(T_base_ee, self.device), self.sdf,
                              self.cloud_arrays, out, index], device=self.device)
        return out.numpy().astype(np.float64), index.numpy()

    def field_samples(self, T_world_base: np.ndarray, p_base: np.ndarray) -> np.ndarray:
        """Phi(T_world_base[k] p_base[i]), (K, P) float64, m: the field the filter weighs with
        (the grid, or the mesh in exact mode) at points (P, 3) of the base frame under K poses."""
        T_world_base = np.asarray(T_world_base).reshape(-1, 7)
        p_base = np.ascontiguousarray(np.asarray(p_base, dtype=np.float32).reshape(-1, 3))
        out = wp.empty((len(T_world_base), len(p_base)), dtype=wp.float32, device=self.device)
        if out.size:
            wp.launch(kernels.field_samples, dim=out.shape,
                      inputs=[_transforms(T_world_base, self.device), wp.array(p_base, dtype=wp.vec3, device=self.device),
                              self.sdf, out], device=self.device)
        return out.numpy().astype(np.float64)

    def point_distances(self, T_world_base: np.ndarray, T_base_ee: np.ndarray, point: np.ndarray) -> np.ndarray:
        """d[k, j] = Phi(T_world_base[k] Gamma_j p_point[j]), (K, J) float64, m: one point of the
        hand per event (the derivatives of `distances` where `nearest` gave the point)."""
        T_world_base = np.asarray(T_world_base).reshape(-1, 7)
        T_base_ee = np.asarray(T_base_ee).reshape(-1, 7)
        out = wp.empty((len(T_world_base), len(T_base_ee)), dtype=wp.float32, device=self.device)
        if out.size:
            wp.launch(kernels.point_distances, dim=out.shape,
                      inputs=[_transforms(T_world_base, self.device), _transforms(T_base_ee, self.device),
                              wp.array(np.asarray(point, dtype=np.int32), dtype=wp.int32, device=self.device),
                              self.sdf, self.cloud_arrays, out], device=self.device)
        return out.numpy().astype(np.float64)

    def plan(self, m: int, j: int, ordered: bool | None = None) -> "WeightsPlan":
        """The weights of M particles under J events, packed for repeated calls (WeightsPlan)."""
        return WeightsPlan(self, m, j, ordered)

    def log_likelihoods(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray,
                        anchor: np.ndarray | None = None) -> wp.array:
        """(M, J) float32 log-factors of Eq. weight, on the device, in a new array. anchor: a
        T_world_base (7,) near the particles (the last estimate) whose SDF samples at the hand's
        points prune clusters and points for all of them; the result is the same with or without
        it, only faster where the particles are close."""
        out = wp.empty((particles.shape[0], len(contact)), dtype=wp.float32, device=self.device)
        return self._one_off(particles, T_base_ee, contact).log_likelihoods(particles, anchor, out)

    def log_weights(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray,
                    anchor: np.ndarray | None = None) -> wp.array:
        """sum_j log-factors per particle, (M,) float32, on the device, in a new array (anchor: as
        log_likelihoods)."""
        out = wp.empty(particles.shape[0], dtype=wp.float32, device=self.device)
        return self._one_off(particles, T_base_ee, contact).log_weights(particles, anchor, out)

    def _one_off(self, particles: wp.array, T_base_ee: np.ndarray, contact: np.ndarray) -> "WeightsPlan":
        plan = self.plan(particles.shape[0], len(contact))
        plan.set_events(T_base_ee, contact)
        return plan


class _Packed:
    """One kernel launch with its arguments packed once (warp's record_cmd): a call sets only the
    arguments named and runs it. Packing the structs of a launch is most of its host time (on warp
    1.4, ~15 us for the weight kernel against ~1 us packed), which a filter step pays a dozen times."""

    def __init__(self, kernel, dim, inputs: list, device: str):
        self.cmd = wp.launch(kernel, dim=dim, inputs=inputs, device=device, record_cmd=True)
        self.index = {a.label: i for i, a in enumerate(kernel.adj.args)}

    def __call__(self, **changed) -> None:
        for name, value in changed.items():
            self.cmd.set_param_at_index(self.index[name], value)
        self.cmd.launch()


def _upload(dst: wp.array, values: np.ndarray) -> None:
    """values -> dst (same shape): in place on the CPU, one copy to a GPU."""
    if dst.device.is_cpu:
        dst.numpy()[...] = values
    else:
        wp.copy(dst, wp.array(np.ascontiguousarray(values), dtype=dst.dtype, device="cpu"))


def _download(src: wp.array) -> np.ndarray:
    """A host copy of src (on the CPU its numpy view would change with the next launch)."""
    return src.numpy().copy() if src.device.is_cpu else src.numpy()


def _wp_transform(T: np.ndarray) -> wp.transform:
    # (from a list of floats: from numpy arrays warp 1.4 takes ~60 us)
    return wp.transform(*np.asarray(T, dtype=np.float32).tolist())


class WeightsPlan:
    """Eq. weight for M particles and J events: the events and the anchor's samples on the device,
    the launches packed once. `set_events` uploads an action's events; each evaluation then sets
    only the particles, the anchor pose and the output."""

    def __init__(self, model: FilterModel, m: int, j: int, ordered: bool | None = None):
        """ordered: weigh the particles in the order of where they put the hand
        (`kernels.hand_order_keys`), the same values faster on a GPU; None: on a GPU only (on the
        CPU, whose threads take contiguous ranges, the order would give one thread the costly ones)."""
        if m < 1 or j < 1:
            raise ValueError(f"WeightsPlan needs at least one particle and one event, got M = {m}, J = {j}")
        d, cloud = model.device, model.cloud
        self.model, self.m, self.j = model, m, j
        self.gamma = wp.empty(j, dtype=wp.transform, device=d)
        self.contact = wp.empty(j, dtype=wp.int32, device=d)
        a = kernels.Anchor()
        a.enabled, a.near, a.T_world_base = 0, kernels.ANCHOR_NEAR, wp.transform_identity()
        n, k = (len(cloud.points), len(cloud.cluster_start)) if model.config.cull else (1, 1)
        a.points = wp.zeros((j, n), dtype=wp.vec2, device=d)
        a.clusters = wp.zeros((j, k), dtype=wp.vec2, device=d)
        self.anchor = a
        self._anchor_samples = _Packed(kernels.anchor_samples, (j, k), [a.T_world_base, self.gamma, model.sdf,
                                                                       model.cloud_arrays, a.points, a.clusters], d)
        self.ordered = not wp.get_device(d).is_cpu if ordered is None else bool(ordered)
        # unordered, the identity; ordered, 2M for radix_sort_pairs' scratch space, and the keys
        self.order = wp.array(np.tile(np.arange(m, dtype=np.int32), 2 if self.ordered else 1), dtype=wp.int32,
                              device=d)
        if self.ordered:
            self.keys = wp.zeros(2 * m, dtype=wp.int32, device=d)
            self._keys = _Packed(kernels.hand_order_keys, m, [None, self.gamma, model.cloud_arrays,
                                                              model.order_origin, model.order_inv_cell, self.keys,
                                                              self.order], d)
        self._ll = [_Packed(kernels.event_log_likelihood, (j, i1 - i0),
                            [None, self.gamma, self.contact, model.sdf, model.cloud_arrays, model.params, a,
                             self.order, i0, None], d)
                    for i0, i1 in kernels.split_ranges(m, d, model.config.threads)]
        self.ll = wp.empty((m, j), dtype=wp.float32, device=d)
        self._sum = _Packed(kernels.sum_log_weights, m, [self.ll, 0, None], d)

    def set_events(self, T_base_ee: np.ndarray, contact: np.ndarray) -> None:
        """The action's Gamma(q_j) (J, 7) and c_j (J,)."""
        _upload(self.gamma, np.asarray(T_base_ee, dtype=np.float32).reshape(self.j, 7))
        _upload(self.contact, np.asarray(contact, dtype=np.int32).reshape(self.j))

    def log_likelihoods(self, particles: wp.array, anchor: np.ndarray | None, out: wp.array) -> wp.array:
        """(M, J) log-factors into out (FilterModel.log_likelihoods)."""
        a = self.anchor
        a.enabled = 0 if anchor is None or not self.model.config.cull else 1
        if a.enabled:
            a.T_world_base = _wp_transform(anchor)
            self._anchor_samples(anchor_T_world_base=a.T_world_base)
        if self.ordered:
            self._keys(particles=particles)
            radix_sort_pairs(self.keys, self.order, self.m)
        kernels.run_parallel([lambda f=f: f(particles=particles, anchor=a, out=out) for f in self._ll])
        return out

    def log_weights(self, particles: wp.array, anchor: np.ndarray | None, out: wp.array) -> wp.array:
        """(M,) sums of the log-factors into out (FilterModel.log_weights)."""
        self.log_likelihoods(particles, anchor, self.ll)
        self._sum(out=out)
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


class _Reduction:
    """One reduction kernel's (chunks, W) float64 partials on the device, summed there by groups
    of chunks (kernels.sum_chunks) into the (groups, W) rows the host reads and adds."""

    def __init__(self, chunks: int, group: int, width: int, device: str):
        g = (chunks + group - 1) // group
        self.partials = wp.empty((chunks, width), dtype=wp.float64, device=device)
        self.groups = wp.empty((g, width), dtype=wp.float64, device=device)
        self.group = _Packed(kernels.sum_chunks, (g, width), [self.partials, group, self.groups], device)

    def total(self) -> np.ndarray:
        """(W,) the sum of the groups' rows (group() first)."""
        return _download(self.groups).sum(axis=0)

    def read(self) -> np.ndarray:
        """(W,) the sum of the partials: by groups on the device, then the groups on the host."""
        self.group()
        return self.total()


class StepBuffers:
    """A filter step's device buffers and packed launches for M particles besides the weights':
    the motion model, WeightedSet's statistics, and a pair of particle arrays that resampling and
    the motion model alternate between. A filter reuses them every stage instead of allocating a
    dozen arrays (each stage overwrites the partial sums)."""

    TEMPERING_GRID = 32  # exponents tried per round; two rounds resolve lambda to remaining / 1024
    GROUP = 32  # chunks per row the host reads back

    def __init__(self, m: int, device: str):
        d = self.device = device
        self.m = m
        # GPU: many short chunks keep the device busy; CPU (one thread per launch): few long ones
        self.chunk = 1024 if wp.get_device(device).is_cpu else 64
        c = (m + self.chunk - 1) // self.chunk
        self.lmax = wp.empty(1, dtype=wp.float32, device=d)
        self.lambdas = wp.empty(self.TEMPERING_GRID, dtype=wp.float64, device=d)
        self.offsets = wp.empty(c, dtype=wp.float64, device=d)
        self.cdf = wp.empty(m, dtype=wp.float64, device=d)
        self.logw = wp.empty(m, dtype=wp.float32, device=d)  # a stage's log-weights
        self.pair = (wp.empty(m, dtype=wp.transform, device=d), wp.empty(m, dtype=wp.transform, device=d))
        self.moments_of: tuple[int, float] | None = None  # (id, exponent) of the WeightedSet the moments are of
        ch, one = self.chunk, wp.float64(1.0)
        self.tempering, self.moments, self.tangent = (_Reduction(c, self.GROUP, w, d)
                                                      for w in (2 * self.TEMPERING_GRID, 21, 42))
        self.array_max = _Packed(kernels.array_max, c, [None, ch, self.lmax], d)
        self.tempering_sums = _Packed(kernels.tempering_sums, (c, self.TEMPERING_GRID),
                                      [None, self.lmax, self.lambdas, ch, self.tempering.partials], d)
        self.moment_sums = _Packed(kernels.moment_sums, c, [None, None, self.lmax, one, ch, self.moments.partials],
                                   d)
        self.tangent_sums = _Packed(kernels.tangent_sums, c, [None, None, self.lmax, one, wp.transform_identity(),
                                                              ch, self.tangent.partials], d)
        self.chunk_offsets = _Packed(kernels.chunk_offsets, c, [self.moments.partials, self.moments.groups,
                                                                self.GROUP, self.offsets], d)
        self.weight_cdf = _Packed(kernels.weight_cdf, c, [None, self.lmax, one, self.offsets, ch, self.cdf], d)
        self.resample = _Packed(kernels.systematic_resample, m, [None, self.cdf, one, None], d)
        self.perturb = _Packed(kernels.perturb_particles, m, [None, 0, 0.0, 0.0, None], d)

    def other(self, particles: wp.array) -> wp.array:
        """The array of the pair that is not `particles` (an output that cannot alias the input)."""
        return self.pair[1] if particles is self.pair[0] else self.pair[0]


class WeightedSet:
    """Statistics of the particles under one stage's weights w_m = exp(lambda (log l_m - max log l)),
    computed where the particles are: float64 sums over chunks of particles and then over groups
    of chunks in a fixed order (the same on every run), read back as a few rows. Nothing of size
    M leaves the device. buffers: a filter's StepBuffers for M particles (new ones when omitted)."""

    def __init__(self, particles: wp.array, logl: wp.array, device: str, buffers: StepBuffers | None = None):
        self.particles, self.logl, self.device = particles, logl, device
        self.m = particles.shape[0]
        self.buffers = b = buffers or StepBuffers(self.m, device)
        if b.m != self.m or b.device != device:
            raise ValueError(f"StepBuffers for M = {b.m} on {b.device!r}, particles: M = {self.m} on {device!r}")
        b.lmax.fill_(-3.0e38)
        b.array_max(x=logl)
        b.moments_of = None
        self.lam = 1.0
        self._totals: np.ndarray | None = None

    @property
    def lmax(self) -> float:
        """max_m log l_m (read from the device)."""
        return float(self.buffers.lmax.numpy()[0])

    def _tempering_ess(self, lambdas: np.ndarray) -> np.ndarray:
        b = self.buffers
        _upload(b.lambdas, lambdas)
        b.tempering_sums(logl=self.logl)
        s = b.tempering.read()
        return s[: len(lambdas)] ** 2 / s[len(lambdas):]

    def temper(self, remaining: float, min_ess: float) -> float:
        """Set and return the largest lambda <= remaining (to remaining / 1024) whose weights
        keep ESS >= min_ess; at least 1e-3 remaining."""
        self.set_exponent(remaining)
        if self.ess >= min_ess:  # the usual case once the particles are near: no search
            return self.lam
        grid_size = self.buffers.TEMPERING_GRID
        lo, hi = 0.0, remaining
        for _ in range(2):
            grid = lo + (hi - lo) * np.arange(1, grid_size + 1) / grid_size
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
        self.lam, self._totals = float(lam), None

    @property
    def totals(self) -> np.ndarray:
        """(21,) sums of w, w^2, w t (3), w q q^T (16) over the particles (kernels.moment_sums)."""
        if self._totals is None:
            self._moments()
            self._totals = self.buffers.moments.total()
        return self._totals

    def _moments(self) -> None:
        """kernels.moment_sums of this set at its exponent into the buffers' partials and their
        groups, unless they hold them."""
        b = self.buffers
        if b.moments_of != (id(self), self.lam):
            b.moment_sums(particles=self.particles, logl=self.logl, lam=self.lam)
            b.moments.group()
            b.moments_of = (id(self), self.lam)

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
        b = self.buffers
        b.tangent_sums(particles=self.particles, logl=self.logl, lam=self.lam,
                       T_mean_inv=_wp_transform(se3.inverse(mean)))
        s = b.tangent.read()
        total = self.totals[0]
        ev = s[:6] / total
        return s[6:].reshape(6, 6) / total - np.outer(ev, ev)

    def resample(self, rng: np.random.Generator) -> wp.array:
        """M particles by low-variance resampling (one uniform draw from rng), into the buffers'
        particle array that is not this set's."""
        b = self.buffers
        self._moments()  # the chunks' weights and their groups', which the offsets sum
        b.chunk_offsets()
        b.weight_cdf(logl=self.logl, lam=self.lam)
        out = b.other(self.particles)
        b.resample(particles=self.particles, offset=float(rng.uniform()), out=out)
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
        self._buffers: StepBuffers | None = None
        self._plan: WeightsPlan | None = None

    def initialize(self, T_world_base_guess: np.ndarray, half_width_trans: float, half_width_rot: float) -> None:
        """Particles uniform in U(+-e) per axis of the 6-vector about the initial guess X_0."""
        m = self.model.config.particles
        u = self.rng.uniform(-1.0, 1.0, size=(m, 6)) * np.array([half_width_trans] * 3 + [half_width_rot] * 3)
        self.set_particles(se3.compose(np.asarray(T_world_base_guess), se3.pose_from_xyz_rpy(u)))
        self.estimate = np.asarray(T_world_base_guess, dtype=np.float64)
        self.iteration = 0

    def initialize_gaussian(self, T_world_base_guess: np.ndarray, covariance: np.ndarray) -> None:
        """Particles from N(X_0, covariance) in the 6-vector about X_0 (a stored calibration's prior)."""
        m = self.model.config.particles
        u = self.rng.multivariate_normal(np.zeros(6), np.asarray(covariance, dtype=np.float64), size=m)
        self.set_particles(se3.compose(np.asarray(T_world_base_guess), se3.pose_from_xyz_rpy(u)))
        self.estimate = np.asarray(T_world_base_guess, dtype=np.float64)
        self.iteration = 0

    def set_particles(self, T_world_base: np.ndarray) -> None:
        self.particles = _transforms(T_world_base, self.device)

    def particles_numpy(self) -> np.ndarray:
        return self.particles.numpy().astype(np.float64)

    def _work(self, m: int, j: int) -> tuple[StepBuffers, WeightsPlan | None]:
        """This filter's buffers for M particles and J events, made again only when M or J changes."""
        if self._buffers is None or self._buffers.m != m:
            self._buffers, self._plan = StepBuffers(m, self.device), None
        if j and (self._plan is None or self._plan.j != j):
            self._plan = self.model.plan(m, j)
        return self._buffers, self._plan if j else None

    def _perturb(self, particles: wp.array, sigma_trans: float, sigma_rot: float, buffers: StepBuffers) -> wp.array:
        moved = buffers.other(particles)
        buffers.perturb(particles=particles, seed=int(self.rng.integers(0, 2**31 - 1)), sigma_trans=float(sigma_trans),
                        sigma_rot=float(sigma_rot), out=moved)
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
        contact = np.asarray(contact, dtype=np.int32).reshape(-1)
        m = self.particles.shape[0]
        buffers, plan = self._work(m, len(contact))
        logl = buffers.logw
        if plan is not None:  # before any launch: the copies need not wait for the device
            plan.set_events(T_base_ee, contact)
        else:
            logl.zero_()
        particles = self._perturb(self.particles, sigma_trans, sigma_rot, buffers)
        remaining, stages, anchor = 1.0, 0, self.estimate
        while True:
            stages += 1
            if plan is not None:
                plan.log_weights(particles, anchor, logl)
            ws = WeightedSet(particles, logl, self.device, buffers)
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
                                      self.bandwidth * std[3:].mean(), buffers)
        estimate = ws.mean()
        self.particles, self.estimate = ws.resample(self.rng), estimate
        covariance = ws.covariance(estimate)
        return StepResult(estimate, covariance, ws.ess, ws.lam * ws.lmax, stages)
