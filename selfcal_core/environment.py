"""The known environment: meshes placed in the world frame, merged into one closed surface, and
its signed distance field Phi_O sampled on a regular grid (Delta_sdf), built with warp's BVH
queries and cached on disk.

Sign convention: Phi < 0 inside the object, > 0 outside, metres."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from dataclasses import dataclass
from typing import Callable, TypeVar

import numpy as np
import trimesh

from . import se3
from .config import SdfConfig
from .sdf import BRICK, SdfGrid

__all__ = ["Environment", "SdfGrid", "build_sdf", "collision_parts", "from_cache", "load_environment",
           "load_mesh_file", "save_cache", "to_manifold"]

log = logging.getLogger(__name__)

_SDF_FORMAT = 3  # bump when the grid's meaning changes, so old cache files are not reused

_Cached = TypeVar("_Cached")


@dataclass(frozen=True)
class Environment:
    """mesh: the union of all objects in the world frame (watertight). name: for logs.
    convex_parts: convex meshes (world frame) whose union is `mesh`, where known exactly (the
    built-in objects); empty for user meshes, which `collision_parts` decomposes."""

    mesh: trimesh.Trimesh
    name: str
    convex_parts: tuple[trimesh.Trimesh, ...] = ()

    def content_hash(self) -> str:
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.mesh.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.mesh.faces, dtype=np.int64).tobytes())
        return h.hexdigest()[:16]


MESH_FORMATS = ("stl", "obj", "ply", "glb", "gltf", "off")
MAX_FACES = 500_000  # CoACD needed more than this machine's memory on a 2.6M-face mesh
MAX_EXTENT = 10.0  # m: a workcell object larger than this is a unit mistake


def load_mesh_file(path: str) -> trimesh.Trimesh:
    """Load STL/OBJ/PLY/GLB/... as one triangle mesh; refuse empty, non-finite or open meshes
    (after trying to repair small holes), naming the file."""
    if not os.path.isfile(path):
        raise ValueError(f"mesh file {path!r} does not exist")
    ext = os.path.splitext(path)[1].lstrip(".").lower()
    if ext not in MESH_FORMATS:
        raise ValueError(f"mesh file {path!r}: .{ext} is not a mesh format selfcal reads "
                         f"({', '.join('.' + e for e in MESH_FORMATS)})")
    try:
        mesh = trimesh.load(path, force="mesh")
    except ImportError:  # trimesh guessed a text encoding and reached for an optional decoder
        raise ValueError(f"mesh file {path!r} is not a valid .{ext} file (neither its binary nor its text form)") \
            from None
    except Exception as exc:
        raise ValueError(f"mesh file {path!r} could not be read as .{ext}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh file {path!r} holds no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"mesh file {path!r} has non-finite vertex coordinates")
    if len(mesh.faces) > MAX_FACES:
        raise ValueError(f"mesh file {path!r} has {len(mesh.faces)} faces: at most {MAX_FACES} (the convex "
                         f"decomposition runs out of memory on more); simplify it first")
    extent = float(np.max(mesh.extents))
    if extent > MAX_EXTENT:
        raise ValueError(f"mesh file {path!r} is {extent:.4g} m across: selfcal reads metres (a mesh in "
                         f"millimetres is 1000 times too large); scale it to at most {MAX_EXTENT:g} m")
    if not mesh.is_watertight:
        mesh.merge_vertices()
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
        if not mesh.is_watertight:
            raise ValueError(
                f"mesh file {path!r} is not a closed surface and could not be repaired: the SDF needs an inside"
            )
        log.warning("mesh %s was not watertight; repaired (holes filled, normals fixed)", path)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def to_manifold(mesh: trimesh.Trimesh, what: str):
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(mesh.vertices, dtype=np.float32), tri_verts=np.asarray(mesh.faces, dtype=np.uint32)
    ))
    if m.status() != manifold3d.Error.NoError:
        raise ValueError(f"{what} is not a valid closed manifold ({m.status()}); cannot merge it with other objects")
    return m


def load_environment(parts: list[tuple[str | trimesh.Trimesh, np.ndarray]]) -> Environment:
    """parts: (built-in object name, mesh file path, or a convex closed mesh in the object frame
    (a box, a cylinder: scene.py's), T_world_object (7,)). Several parts are unioned so that
    touching or overlapping objects still give one consistent SDF."""
    from .objects import BUILTIN_OBJECTS, manifold_to_trimesh

    if not parts:
        raise ValueError("the environment needs at least one object")
    meshes, names, convex = [], [], []
    for src, T_world_obj in parts:
        T_world_obj = np.asarray(T_world_obj, dtype=np.float64)
        if T_world_obj.shape != (7,) or not np.all(np.isfinite(T_world_obj)):
            raise ValueError(f"pose of {src!r} must be 7 finite numbers (xyz, quat xyzw), got {T_world_obj!r}")
        M = se3.as_matrix(T_world_obj)
        if isinstance(src, trimesh.Trimesh):
            mesh = src.copy()
            convex.append([src.copy().apply_transform(M)])
            src = "convex part"
        elif src in BUILTIN_OBJECTS:
            mesh = BUILTIN_OBJECTS[src].mesh()
            convex.append([p.apply_transform(M) for p in BUILTIN_OBJECTS[src].convex_parts()])
        else:
            mesh = load_mesh_file(src)
            convex.append(None)
        mesh.apply_transform(M)
        meshes.append(mesh)
        names.append(os.path.basename(src))
    # exact parts only when every object has them: a decomposition covers the whole union
    known = tuple(p for ps in convex for p in ps) if all(ps is not None for ps in convex) else ()
    if len(meshes) == 1:
        return Environment(meshes[0], names[0], known)
    import manifold3d

    union = manifold3d.Manifold.batch_boolean([to_manifold(m, n) for m, n in zip(meshes, names)],
                                              manifold3d.OpType.Add)
    return Environment(manifold_to_trimesh(union), "+".join(names), known)


# CoACD for collision: fine (threshold 0.02) and without its remeshing preprocess, which moves
# the surface of an already closed mesh by millimetres
_COLLISION_COACD_THRESHOLD = 0.02


def collision_parts(env: Environment, config: SdfConfig) -> list[trimesh.Trimesh]:
    """Convex meshes (world frame) covering the environment, for a physics engine that collides
    convex shapes only: the exact parts where known, else a CoACD decomposition (cached; how far
    its hulls bulge beyond the real surface is logged, since the simulated object is that much
    bigger than the one the estimator knows)."""
    if env.convex_parts:
        return list(env.convex_parts)
    key = hashlib.sha256(f"coll1|{env.content_hash()}|{_COLLISION_COACD_THRESHOLD}".encode()).hexdigest()[:20]
    path = os.path.join(cache_dir(config), f"collision-{key}.npz")

    def load() -> list[trimesh.Trimesh]:
        with np.load(path) as z:
            return [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"]) for i in range(int(z["count"]))]

    return from_cache(path, load, lambda: _decompose(env, path))


def _decompose(env: Environment, path: str) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(env.mesh.vertices, env.mesh.faces), threshold=_COLLISION_COACD_THRESHOLD,
                            max_convex_hull=-1, preprocess_mode="off", seed=0)
    hulls = [trimesh.Trimesh(v, f).convex_hull for v, f in parts]
    pts = np.concatenate([trimesh.sample.sample_surface(h, 500, seed=0)[0] for h in hulls])
    bulge = float(max(0.0, -trimesh.proximity.signed_distance(env.mesh, pts).min()))
    log.warning("%s: simulated with %d convex parts (CoACD) that bulge up to %.1f mm beyond the mesh",
                env.name, len(hulls), bulge * 1e3)
    arrays = {f"v{i}": h.vertices for i, h in enumerate(hulls)} | {f"f{i}": h.faces for i, h in enumerate(hulls)}
    save_cache(path, count=len(hulls), **arrays)
    return hulls


def cache_dir(config: SdfConfig | None = None) -> str:
    """Where the SDF and segmentation caches live: sdf.cache_dir, else the user's cache folder
    (without a config, as for the robot's converted meshes, always the latter)."""
    if config is not None and config.cache_dir:
        return config.cache_dir
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "selfcal")


@contextlib.contextmanager
def _cache_lock(path: str):
    """Held while one process builds a cache file: the other processes that need the same one
    (the estimator and the planner of a launch both build the run's SDF) wait for it, then read it."""
    import fcntl

    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def from_cache(path: str, load: Callable[[], _Cached | None], build: Callable[[], _Cached]) -> _Cached:
    """load() when the cache file at `path` is there (None: unusable, build it again), else
    build(), which writes it, under a lock: a cache file is built once however many processes
    want it at the same time."""
    def cached() -> _Cached | None:
        return load() if os.path.isfile(path) else None

    out = cached()
    if out is None:
        with _cache_lock(path):
            out = cached()  # another process may have built it while this one waited
            if out is None:
                out = build()
    return out


def save_cache(path: str, compressed: bool = False, **arrays) -> None:
    """Write an npz cache file atomically (a temporary file renamed into place), so that a run
    that is killed, or another process reading the cache, never sees half a file."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + f".tmp{os.getpid()}.npz"
    (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
    os.replace(tmp, path)


def sdf_lattice(env: Environment, config: SdfConfig,
                region: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, tuple[int, int, int]]:
    """(origin (3,) m, shape in nodes) of the grid `build_sdf` makes for these arguments."""
    lo = env.mesh.bounds[0] - config.margin
    hi = env.mesh.bounds[1] + config.margin
    if region is not None:
        lo, hi = np.maximum(lo, region[0]), np.minimum(hi, region[1])
        if np.any(hi - lo < 2 * config.resolution):
            raise ValueError(f"the SDF region {np.round(region, 3).tolist()} does not overlap the object {env.name} "
                             f"({np.round(env.mesh.bounds, 3).tolist()})")
    res = config.resolution
    shape = tuple(int(n) for n in np.ceil((hi - lo) / res).astype(int) + 1)
    origin = np.round(lo / res) * res  # on a lattice, so overlapping regions share nodes
    return origin, shape


def build_sdf(env: Environment, config: SdfConfig, device: str = "cpu",
              region: tuple[np.ndarray, np.ndarray] | None = None) -> SdfGrid:
    """Phi_O on a grid covering the object's bounds plus `config.margin`, cut to `region`
    (lower, upper corners in the world frame, e.g. what the robot can reach) when given.
    Cached under the cache dir keyed by mesh content, resolution, truncation and extent."""
    origin, shape = sdf_lattice(env, config, region)
    res = config.resolution
    key = hashlib.sha256(
        f"{_SDF_FORMAT}|{env.content_hash()}|{res:.9g}|{config.truncation:.9g}|{origin.round(9).tolist()}|{shape}".encode()
    ).hexdigest()[:20]
    path = os.path.join(cache_dir(config), f"sdf-{key}.npz")

    def load() -> SdfGrid | None:
        try:
            with np.load(path) as z:
                bricks, pool, header = z["bricks"], z["pool"], z["header"]
            if (bricks.shape == tuple((n + BRICK - 1) // BRICK for n in shape) and pool.shape[1:] == (BRICK**3,)
                    and pool.dtype == np.uint8 and header.shape == pool.shape[:1]):
                return SdfGrid(bricks, pool, header, shape, origin, res, config.truncation)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("ignoring unreadable SDF cache %s: %s", path, exc)
        return None

    def build() -> SdfGrid:
        from .kernels import compute_sdf_grid
        from .resources import check_sdf_memory

        check_sdf_memory(shape, res, env.name)
        log.info("building SDF of %s: %s nodes at %.1f mm", env.name, "x".join(map(str, shape)), res * 1e3)
        grid = SdfGrid.from_values(compute_sdf_grid(env.mesh, origin, res, shape, config.truncation, device), origin,
                                   res, config.truncation)
        save_cache(path, compressed=True, bricks=grid.bricks, pool=grid.pool, header=grid.header)
        return grid

    return from_cache(path, load, build)
