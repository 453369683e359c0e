"""Built-in objects, made procedurally as boolean unions of convex parts (manifold3d), so the
surface is one closed, self-intersection-free mesh: a concatenation of boxes would keep faces
inside the solid and corrupt the SDF by centimetres. The convex parts themselves are what the
physics simulator collides with: exact, where a convex decomposition of the union would bulge
by up to a centimetre (CoACD at threshold 0.02 on the table: 11.5 mm).

World frame = the object's frame: origin on the floor under the object's centre, z up, the side
facing the robot towards -x. Each object comes with a default robot placement T_world_base (a
Panda on a pedestal beside it) from which the hand reaches several of its faces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from . import se3

__all__ = ["BUILTIN_OBJECTS", "BuiltinObject", "builtin_object", "manifold_to_trimesh", "union"]


def manifold_to_trimesh(m) -> trimesh.Trimesh:
    out = m.to_mesh()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties[:, :3], dtype=np.float64), np.asarray(out.tri_verts, dtype=np.int64),
        process=True,
    )


def _box(lo, hi):
    from manifold3d import Manifold

    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def union(parts):
    from manifold3d import Manifold, OpType

    return Manifold.batch_boolean(list(parts), OpType.Add)


def _table():
    L, W, H, top, leg, inset = 1.2, 0.8, 0.75, 0.04, 0.06, 0.05
    parts = [_box((-L / 2, -W / 2, H - top), (L / 2, W / 2, H))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (L / 2 - inset - leg / 2), sy * (W / 2 - inset - leg / 2)
            parts.append(_box((cx - leg / 2, cy - leg / 2, 0.0), (cx + leg / 2, cy + leg / 2, H - top + 1e-3)))
    # an apron under the top between the legs, as real tables have
    apron, t = 0.08, 0.02
    x0, y0 = L / 2 - inset - leg, W / 2 - inset - leg
    for s in (-1, 1):
        parts.append(_box((-x0, s * y0 - t / 2, H - top - apron), (x0, s * y0 + t / 2, H - top + 1e-3)))
        parts.append(_box((s * x0 - t / 2, -y0, H - top - apron), (s * x0 + t / 2, y0, H - top + 1e-3)))
    return parts


def _shelf():
    W, D, H, t = 0.8, 0.35, 1.2, 0.02
    parts = [
        _box((-D / 2, -W / 2, 0), (D / 2, -W / 2 + t, H)),  # side panels
        _box((-D / 2, W / 2 - t, 0), (D / 2, W / 2, H)),
        _box((D / 2 - 0.01, -W / 2, 0), (D / 2, W / 2, H)),  # back panel
    ]
    for z in (0.05, 0.42, 0.79, H - t):  # boards: bottom (on a plinth), two shelves, top
        parts.append(_box((-D / 2, -W / 2, z), (D / 2, W / 2, z + t)))
    parts.append(_box((-D / 2 + 0.02, -W / 2, 0), (D / 2, W / 2, 0.05)))  # plinth, set back 2 cm
    return parts


def _nightstand():
    W, D = 0.5, 0.4
    # the body with a 1.5 cm deep drawer recess in its front, as boxes around the recess
    x_recess, y_recess, z0, z1 = -D / 2 + 0.015, W / 2 - 0.03, 0.32, 0.48
    parts = [
        _box((x_recess, -W / 2, 0.1), (D / 2, W / 2, 0.52)),
        _box((-D / 2, -W / 2, 0.1), (x_recess + 1e-3, W / 2, z0)),
        _box((-D / 2, -W / 2, z1), (x_recess + 1e-3, W / 2, 0.52)),
        _box((-D / 2, -W / 2, z0 - 1e-3), (x_recess + 1e-3, -y_recess, z1 + 1e-3)),
        _box((-D / 2, y_recess, z0 - 1e-3), (x_recess + 1e-3, W / 2, z1 + 1e-3)),
        _box((-D / 2 - 0.02, -W / 2 - 0.02, 0.52 - 1e-3), (D / 2 + 0.02, W / 2 + 0.02, 0.55)),
    ]
    handle = _box((-D / 2 - 0.03, -0.06, 0.39), (-D / 2 + 0.005, 0.06, 0.41))
    parts.append(handle)
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (D / 2 - 0.03), sy * (W / 2 - 0.03)
            parts.append(_box((cx - 0.02, cy - 0.02, 0), (cx + 0.02, cy + 0.02, 0.1 + 1e-3)))
    return parts


def _winerack():
    from manifold3d import Manifold

    W, D, H, post = 0.6, 0.3, 0.6, 0.03
    parts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (D / 2 - post / 2), sy * (W / 2 - post / 2)
            parts.append(_box((cx - post / 2, cy - post / 2, 0), (cx + post / 2, cy + post / 2, H)))
    # each row: side rails front-to-back along the posts, and two side-to-side rods that the
    # bottles rest on, one near the front and one near the back
    rod = Manifold.cylinder(W - post, 0.01, 0.01, 24, True).rotate((90.0, 0.0, 0.0))
    for z in (0.12, 0.27, 0.42, 0.57):
        for s in (-1, 1):
            y = s * (W / 2 - post / 2)
            parts.append(_box((-D / 2, y - 0.01, z - 0.015), (D / 2, y + 0.01, z + 0.015)))
        for x in (-D / 2 + 0.05, D / 2 - 0.05):
            parts.append(rod.translate((x, 0.0, z)))
    return parts


def _beanbag():
    from manifold3d import Manifold

    blob = Manifold.sphere(1.0, 96)

    def lumpy(v):
        v = np.asarray(v, dtype=np.float64)
        r = np.linalg.norm(v, axis=1, keepdims=True)
        theta = np.arctan2(v[:, 1], v[:, 0])[:, None]
        phi = np.arccos(np.clip(v[:, 2:3] / r, -1, 1))
        k = 1.0 + 0.07 * np.sin(3 * theta) * np.sin(phi) ** 2 + 0.05 * np.cos(2 * phi) - 0.12 * np.exp(
            -((phi / 0.6) ** 2)
        )  # three soft lobes and a dent on top, where someone sat
        return v * k * np.array([0.38, 0.34, 0.28])

    blob = blob.warp_batch(lumpy).translate((0.0, 0.0, 0.2))
    # flattened bottom on the floor; the lobes and the dent are too shallow to make it concave
    # (its hull is within 0.1 mm of it, a test checks), so it is one convex part
    return [(blob ^ _box((-1, -1, 0.0), (1, 1, 1))).hull()]


@dataclass(frozen=True)
class BuiltinObject:
    name: str
    build: object  # () -> list of convex manifold3d.Manifold parts whose union is the object
    # T_world_base of the default robot placement: (x, y, z, roll, pitch, yaw)
    default_base_xyz_rpy: tuple[float, float, float, float, float, float]
    description: str

    def mesh(self) -> trimesh.Trimesh:
        return manifold_to_trimesh(union(self.build()))

    def convex_parts(self) -> list[trimesh.Trimesh]:
        """The convex parts whose union is `mesh()` (they overlap; the object frame)."""
        return [manifold_to_trimesh(p) for p in self.build()]

    @property
    def default_T_world_base(self) -> np.ndarray:
        return se3.pose_from_xyz_rpy(self.default_base_xyz_rpy)


BUILTIN_OBJECTS = {
    o.name: o
    for o in [
        BuiltinObject("table", _table, (-0.75, -0.30, 0.75, 0.0, 0.0, 0.0),
                      "1.2 x 0.8 x 0.75 m table: 4 cm top, 6 cm legs, apron"),
        BuiltinObject("shelf", _shelf, (-0.62, 0.0, 0.55, 0.0, 0.0, 0.0),
                      "0.8 x 0.35 x 1.2 m open bookshelf: side panels, back, two shelves, plinth"),
        BuiltinObject("nightstand", _nightstand, (-0.58, 0.05, 0.45, 0.0, 0.0, 0.0),
                      "0.5 x 0.4 x 0.55 m nightstand: overhanging top, drawer recess, handle, legs"),
        BuiltinObject("winerack", _winerack, (-0.55, 0.0, 0.45, 0.0, 0.0, 0.0),
                      "0.6 x 0.3 x 0.6 m wine rack: corner posts, side rails, bottle rods"),
        BuiltinObject("beanbag", _beanbag, (-0.6, 0.0, 0.3, 0.0, 0.0, 0.0),
                      "a rigid, lumpy beanbag about 0.76 x 0.68 x 0.5 m"),
    ]
}


def builtin_object(name: str) -> BuiltinObject:
    try:
        return BUILTIN_OBJECTS[name]
    except KeyError:
        raise ValueError(f"unknown object {name!r}: built-in objects are {', '.join(BUILTIN_OBJECTS)}") from None
