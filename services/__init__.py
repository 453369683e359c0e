"""The selfcal processes: one module per service, the wire format, the launcher and the CLI."""

import os
from importlib.metadata import PackageNotFoundError, version

# Each selfcal process runs beside others (launch starts six, bench runs them side by side):
# OpenBLAS's threads, one per core in each process, then spin against each other, and small
# products (trimesh's closest points) took minutes instead of seconds. What scales is in warp.
# Set before numpy loads; a value the user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

try:
    __version__ = version("selfcal")
except PackageNotFoundError:  # run from a source tree that was not installed
    __version__ = "0+unknown"
