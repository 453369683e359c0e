"""Convex pieces of a closed mesh, for a physics engine that collides convex shapes only (MuJoCo
takes a mesh geom's convex hull: the Kinova's hand hull stands up to 11.2 mm off its mesh, its
fingers' 3.6-4.2 mm, and the simulated touches were biased by millimetres).

The pieces come from halving the mesh by axis-aligned planes until each piece's hull bulges no
more than `tolerance` beyond the piece (manifold3d's exact split, so the pieces tile the mesh).
CoACD does better with fewer pieces but took 22-28 s a Kinova finger and did not end on its
44,000-face hand in 15 minutes; this takes seconds, and is cached per mesh content."""

from __future__ import annotations

import hashlib
import logging
import os

import numpy as np
import trimesh

from .environment import cache_dir, from_cache, save_cache, to_manifold
from .objects import manifold_to_trimesh

__all__ = ["PIECE_TOLERANCE", "convex_pieces", "hull_bulge"]

log = logging.getLogger(__name__)

# m: how far a piece's hull may stand off the mesh. The hull itself where that holds (the Panda's
# hand parts, the UR5's gripper, the xArm's probe); the Kinova's fingers 2 and 5 pieces, its hand
# 66 (12.6 s on two cores, once), the UR5's wrist_3_link 19. At 2 mm: 26, 10, 141 and 95
PIECE_TOLERANCE = 0.003
_CUTS = (0.25, 0.5, 0.75)  # where across a piece's side a cut may go
_MAX_SAMPLES = 200_000  # of a surface at most (a piece's bulge is measured to within their spacing)


def hull_bulge(mesh: trimesh.Trimesh, hull: trimesh.Trimesh, spacing: float, seed: int = 0) -> float:
    """m, how far the hull's surface stands off the mesh's at most: from samples of the hull's
    surface to the nearest of the mesh's, both `spacing` (m) apart (the hull holds the mesh: a
    point of its surface is outside the mesh or on it)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)

    def samples(m: trimesh.Trimesh) -> np.ndarray:
        return trimesh.sample.sample_surface(m, int(np.clip(m.area / spacing**2, 2000, _MAX_SAMPLES)), seed=rng)[0]

    return float(cKDTree(samples(mesh)).query(samples(hull))[0].max())


def convex_pieces(mesh: trimesh.Trimesh, what: str, tolerance: float = PIECE_TOLERANCE) -> list[trimesh.Trimesh]:
    """Convex meshes, in the mesh's frame, whose union is the mesh's closed shells' union to
    within `tolerance` (m); [its hull] where that is within it already. Cached per mesh content.
    `what` names the mesh in the log."""
    if not tolerance > 0:
        raise ValueError(f"convex_pieces: tolerance {tolerance!r} m: expected > 0")
    v, f = np.ascontiguousarray(mesh.vertices, dtype=np.float64), np.ascontiguousarray(mesh.faces, dtype=np.int64)
    key = hashlib.sha256(b"pieces3|" + v.tobytes() + f.tobytes() + repr(tolerance).encode()).hexdigest()[:20]
    path = os.path.join(cache_dir(), "meshes", f"pieces-{key}.npz")

    def load() -> list[trimesh.Trimesh]:
        with np.load(path) as z:
            return [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"], process=False) for i in range(int(z["count"]))]

    def build() -> list[trimesh.Trimesh]:
        hulls = _split(mesh, what, tolerance)
        if len(hulls) > 1:
            log.info("%s: %d convex pieces (hull bulge <= %.1f mm)", what, len(hulls), tolerance * 1e3)
        save_cache(path, count=len(hulls), **{f"v{i}": h.vertices for i, h in enumerate(hulls)},
                   **{f"f{i}": h.faces for i, h in enumerate(hulls)})
        return hulls

    return from_cache(path, load, build)


def _split(mesh: trimesh.Trimesh, what: str, tolerance: float) -> list[trimesh.Trimesh]:
    import manifold3d

    shells = mesh.split(only_watertight=True)
    if not shells:
        log.warning("%s: no closed shell to split; collided as its convex hull", what)
        return [mesh.convex_hull]
    # the shells' union first: a mesh of overlapping shells (the Kinova's hand) has no inside to split
    todo = [manifold3d.Manifold.batch_boolean([to_manifold(s, what) for s in shells], manifold3d.OpType.Add)]
    out = []
    while todo:
        m = todo.pop()
        if m.is_empty():
            continue
        piece = manifold_to_trimesh(m)
        hull = piece.convex_hull
        lo, hi = piece.bounds
        size = hi - lo
        if size.max() <= 2 * tolerance or hull_bulge(piece, hull, tolerance / 4) <= tolerance:
            out.append(hull)
            continue
        todo += _best_halves(m, lo, size, tolerance)
    return out


def _best_halves(m, lo: np.ndarray, size: np.ndarray, tolerance: float) -> list:
    """The two halves of manifold m by the plane (across an axis wider than 2 tolerance, at a
    quarter, half or three quarters) whose hulls have the least volume together: it cuts a recess
    off where the middle would cut through it (the UR5's wrist_3_link: 19 pieces, 154 halving at
    the middle of the longest side)."""
    best = None
    for axis in np.nonzero(size > 2 * tolerance)[0]:
        normal = np.eye(3)[axis].tolist()
        for at in _CUTS:
            halves = [h for h in m.split_by_plane(normal, float(lo[axis] + at * size[axis])) if not h.is_empty()]
            volume = sum(manifold_to_trimesh(h).convex_hull.volume for h in halves)
            if best is None or volume < best[0]:
                best = (volume, halves)
    return best[1]
