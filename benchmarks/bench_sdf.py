"""The SDF of each built-in object: build time and memory, dense against sparse, one table.

    python benchmarks/bench_sdf.py [--resolution 0.002] [--truncation 0.05] [--device cpu|cuda]
                                   [--objects table,shelf]

The grid covers what the hand can reach with the base anywhere in the initial uncertainty about
the object's default placement (as `selfcal calibrate` builds it). dense = a float32 array of
every node (what the filter held before the sparse grid); sparse = bricks of 8^3 one-byte nodes
where the surface is within the truncation, 4 bytes per brick elsewhere. Built in a fresh cache
folder each time. Needs the full install (object meshes, robot model for the reach)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from selfcal_core.calibrate import reach_radius, sdf_region  # noqa: E402
from selfcal_core.config import CalibrationConfig  # noqa: E402
from selfcal_core.environment import build_sdf  # noqa: E402
from selfcal_core.objects import BUILTIN_OBJECTS  # noqa: E402
from selfcal_core.robot import RobotModel  # noqa: E402
from selfcal_core.scene import load_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=float, default=0.002)
    ap.add_argument("--truncation", type=float, default=0.05, help="sdf.truncation (m): how far the bricks reach")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--objects", default=",".join(BUILTIN_OBJECTS))
    a = ap.parse_args()
    config = CalibrationConfig().replace(**{"sdf.resolution": a.resolution, "sdf.truncation": a.truncation})
    reach = reach_radius(RobotModel.load(config.robot))
    print(f"SDF at {a.resolution * 1e3:g} mm, truncation {config.sdf.truncation * 100:g} cm, device {a.device}")
    print("| object | nodes | dense float32 MB | sparse MB | stored bricks | build s |")
    print("|---|--:|--:|--:|--:|--:|")
    for name in a.objects.split(","):
        scene = load_scene(name)
        env = scene.env
        region = sdf_region(config, reach, scene.T_world_base_default)
        with tempfile.TemporaryDirectory() as cache:
            t = time.perf_counter()
            grid = build_sdf(env, dataclasses.replace(config.sdf, cache_dir=cache), a.device, region)
            dt = time.perf_counter() - t
        n = int(np.prod(grid.shape))
        print(f"| {name} | {'x'.join(map(str, grid.shape))} | {n * 4 / 1e6:.0f} | {grid.nbytes / 1e6:.1f} | "
              f"{len(grid.pool)} of {grid.bricks.size} ({100 * len(grid.pool) / grid.bricks.size:.0f}%) | {dt:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()
