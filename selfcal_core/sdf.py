"""The signed distance grid Phi_O (numpy only, so the filter imports without mesh libraries)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SdfGrid"]


@dataclass(frozen=True)
class SdfGrid:
    """Phi_O at the nodes origin + (i, j, k) * resolution, clamped to +-truncation.

    values: (nx, ny, nz) float32, m. origin: (3,) float64, m, world frame."""

    values: np.ndarray
    origin: np.ndarray
    resolution: float
    truncation: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)

    @property
    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.resolution

    def sample(self, p_world: np.ndarray) -> np.ndarray:
        """Trilinear Phi at points (..., 3), float64: the reference for the warp `sdf_sample`.
        Outside the grid: the value at the nearest grid point plus the distance to it."""
        p = np.asarray(p_world, dtype=np.float64)
        g = (p - self.origin) / self.resolution
        hi = np.asarray(self.shape, dtype=np.float64) - 1.0
        c = np.clip(g, 0.0, hi)
        outside = np.linalg.norm(g - c, axis=-1) * self.resolution
        i0 = np.minimum(np.floor(c).astype(np.int64), np.asarray(self.shape) - 2)
        f = c - i0
        v = self.values  # float32; the gathered corners are promoted (converting the grid costs ~0.1 s)
        out = np.zeros(p.shape[:-1])
        for dx in (0, 1):
            wx = f[..., 0] if dx else 1.0 - f[..., 0]
            for dy in (0, 1):
                wy = f[..., 1] if dy else 1.0 - f[..., 1]
                for dz in (0, 1):
                    wz = f[..., 2] if dz else 1.0 - f[..., 2]
                    out += wx * wy * wz * v[i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz]
        return out + outside
