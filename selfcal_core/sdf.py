"""The signed distance grid Phi_O (numpy only, so the filter imports without mesh libraries).

Stored sparse: the nodes in bricks of 8^3. A node's value is first quantized to int16 over
+-truncation (1.5 um steps at 5 cm); a brick then keeps its lowest value and a stride (its span
over 255, in those steps) and one byte per node: base + byte * stride. A distance changes by at
most 7 sqrt(3) Delta across a brick, so the stride is at most 63 steps at 2 mm (96 um; a node is
off by half of it, `node_error`). A brick whose nodes all sit at the truncation, far from the
surface, is stored as its sign alone. The table's 2 mm grid of the robot's reach: 503 MB as dense
float32, 38 MB so (bench_sdf.py). Every node reads back (`nodes`) as the same float32 the kernel
computes from the same integers, so the filter's results do not depend on the storage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BRICK", "FAR_INSIDE", "FAR_OUTSIDE", "SdfGrid", "dequantize", "quantize", "quantum"]

BRICK = 8  # nodes per brick edge
FAR_OUTSIDE, FAR_INSIDE = -1, -2  # brick codes: every node +truncation / -truncation
_Q = 32767.0
_LEVELS = 255  # a node's byte: 0 .. 255 strides above its brick's base


def quantize(values: np.ndarray, truncation: float) -> np.ndarray:
    """int16 over +-truncation."""
    return np.round(np.clip(values, -truncation, truncation) / truncation * _Q).astype(np.int16)


def dequantize(q: np.ndarray, truncation: float) -> np.ndarray:
    """float32 metres of values in quantization steps (the kernel computes the same product)."""
    return q.astype(np.float32) * quantum(truncation)


def quantum(truncation: float) -> np.float32:
    """m per quantization step (float32, as the kernels multiply)."""
    return np.float32(truncation / _Q)


@dataclass(frozen=True)
class SdfGrid:
    """Phi_O at the nodes origin + (i, j, k) * resolution, clamped to +-truncation.

    bricks: (bx, by, bz) int32, for the brick of nodes [8b, 8b + 8) per axis: its row in `pool`,
    or FAR_OUTSIDE / FAR_INSIDE. pool: (n, 512) uint8, the stored bricks' nodes, x-major within a
    brick. header: (n,) int32, per stored brick base << 16 | stride, in quantization steps: a
    node's value is base + pool * stride steps. shape: nodes per axis. origin: (3,) float64, m,
    world frame."""

    bricks: np.ndarray
    pool: np.ndarray
    header: np.ndarray
    shape: tuple[int, int, int]
    origin: np.ndarray
    resolution: float
    truncation: float

    @classmethod
    def from_quantized(cls, q: np.ndarray, origin, resolution: float, truncation: float) -> "SdfGrid":
        """From a dense (nx, ny, nz) int16 grid of quantize()d values."""
        shape = tuple(int(n) for n in q.shape)
        nb = [(n + BRICK - 1) // BRICK for n in shape]
        padded = np.full([b * BRICK for b in nb], np.int16(_Q), dtype=np.int16)
        padded[: shape[0], : shape[1], : shape[2]] = q
        # (bx, by, bz, 8, 8, 8): brick index first, then the node within the brick
        blocks = padded.reshape(nb[0], BRICK, nb[1], BRICK, nb[2], BRICK).transpose(0, 2, 4, 1, 3, 5)
        far_out = (blocks == np.int16(_Q)).all(axis=(3, 4, 5))
        far_in = (blocks == np.int16(-_Q)).all(axis=(3, 4, 5))
        stored = ~(far_out | far_in)
        bricks = np.where(far_out, FAR_OUTSIDE, FAR_INSIDE).astype(np.int32)
        bricks[stored] = np.arange(int(stored.sum()), dtype=np.int32)
        values = blocks[stored].reshape(-1, BRICK**3).astype(np.int32)
        base = values.min(axis=1)
        stride = np.maximum(1, -(-(values.max(axis=1) - base) // _LEVELS))  # ceil(span / 255)
        pool = np.round((values - base[:, None]) / stride[:, None]).astype(np.uint8)
        header = ((base << 16) | stride).astype(np.int32)
        return cls(bricks, np.ascontiguousarray(pool), header, shape, np.asarray(origin, dtype=np.float64),
                   float(resolution), float(truncation))

    @classmethod
    def from_values(cls, values: np.ndarray, origin, resolution: float, truncation: float) -> "SdfGrid":
        """From a dense float grid in metres (quantized)."""
        return cls.from_quantized(quantize(values, truncation), origin, resolution, truncation)

    @property
    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.resolution

    @property
    def nbytes(self) -> int:
        return self.bricks.nbytes + self.pool.nbytes + self.header.nbytes

    @property
    def node_error(self) -> float:
        """m: how far a node's value can be from the clamped distance it quantizes (half an int16
        step, half the largest stride)."""
        stride = int((self.header & 0xFFFF).max()) if len(self.header) else 0
        return float(quantum(self.truncation)) * 0.5 * (1 + stride)

    def nodes(self, i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
        """float32 values at integer node indices (any shape, inside the grid)."""
        b = self.bricks[i // BRICK, j // BRICK, k // BRICK]
        row = np.maximum(b, 0)
        u = self.pool.reshape(-1)[row * BRICK**3 + ((i % BRICK) * BRICK + j % BRICK) * BRICK + k % BRICK]
        h = self.header[row] if len(self.header) else np.zeros_like(b)
        q = (h >> 16) + u.astype(np.int32) * (h & 0xFFFF)
        q = np.where(b == FAR_OUTSIDE, np.int32(_Q), np.where(b == FAR_INSIDE, np.int32(-_Q), q))
        return dequantize(q, self.truncation)

    def dense(self) -> np.ndarray:
        """(nx, ny, nz) float32, m: the whole grid (for tests and small grids)."""
        i, j, k = np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij")
        return self.nodes(i, j, k)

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
        out = np.zeros(p.shape[:-1])
        for dx in (0, 1):
            wx = f[..., 0] if dx else 1.0 - f[..., 0]
            for dy in (0, 1):
                wy = f[..., 1] if dy else 1.0 - f[..., 1]
                for dz in (0, 1):
                    wz = f[..., 2] if dz else 1.0 - f[..., 2]
                    out += wx * wy * wz * self.nodes(i0[..., 0] + dx, i0[..., 1] + dy, i0[..., 2] + dz)
        return out + outside
