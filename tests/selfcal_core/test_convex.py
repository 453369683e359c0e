"""Convex pieces of a concave mesh (what MuJoCo collides instead of its hull): they tile the mesh,
stand off it by no more than the tolerance, and a convex mesh stays one piece."""

import numpy as np
import pytest
import trimesh

from selfcal_core import convex


def _l_block() -> trimesh.Trimesh:
    """An L of two 10 x 2 x 2 cm bars that overlap at its corner, concatenated, not unioned (as
    the Kinova's hand mesh is): its hull stands up to 4 cm off it across the inner corner."""
    a = trimesh.creation.box(extents=[0.10, 0.02, 0.02])
    a.apply_translation([0.05, 0.01, 0.01])
    b = trimesh.creation.box(extents=[0.02, 0.10, 0.02])
    b.apply_translation([0.01, 0.05, 0.01])
    return trimesh.util.concatenate([a, b])


def test_a_concave_mesh_is_tiled_by_pieces_within_the_tolerance():
    mesh, tol = _l_block(), 0.002
    whole = trimesh.boolean.union(mesh.split(), engine="manifold")
    assert convex.hull_bulge(whole, whole.convex_hull, tol / 4) == pytest.approx(0.04, abs=tol)
    pieces = convex.convex_pieces(mesh, "the L", tol)
    assert len(pieces) >= 2 and all(p.is_convex for p in pieces)
    # the pieces fill the L and stand out of it by the tolerance at most (float64 truth: the
    # distance of points of each piece's surface outside the L to the L's surface)
    assert sum(p.volume for p in pieces) == pytest.approx(whole.volume, rel=1e-3)
    pts = np.concatenate([trimesh.sample.sample_surface(p, 2000, seed=1)[0] for p in pieces])
    outside = ~whole.contains(pts)
    gap = np.abs(trimesh.proximity.signed_distance(whole, pts[outside])) if outside.any() else np.zeros(1)
    assert gap.max() <= tol + 1e-6


def test_a_convex_mesh_is_its_own_hull_and_the_pieces_are_cached(monkeypatch):
    box = trimesh.creation.box(extents=[0.04, 0.03, 0.02])
    (piece,) = convex.convex_pieces(box, "a box")
    assert np.allclose(sorted(map(tuple, piece.vertices)), sorted(map(tuple, box.vertices)))
    mesh = _l_block()
    first = convex.convex_pieces(mesh, "the L")
    monkeypatch.setattr(convex, "_split", lambda *a: pytest.fail("built again, not read from the cache"))
    again = convex.convex_pieces(mesh, "the L")
    assert len(again) == len(first) and all(np.allclose(a.vertices, b.vertices) for a, b in zip(again, first))


def test_a_tolerance_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match=r"tolerance 0.0 m: expected > 0"):
        convex.convex_pieces(_l_block(), "the L", 0.0)
