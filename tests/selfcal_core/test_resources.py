"""Work that would not fit is refused before it starts, and a long SDF build stops on SIGINT."""

import re
import signal
import subprocess
import sys
import time

import pytest

from selfcal_core.config import CalibrationConfig
from selfcal_core.resources import BYTES_PER_PARTICLE, available_memory, check_memory, check_sdf_memory


def test_particles_beyond_the_free_memory_are_refused_with_the_numbers():
    free = available_memory("cpu")
    assert free is not None and free > 2**28
    fits = CalibrationConfig().replace(**{"filter.particles": int(0.1 * free / BYTES_PER_PARTICLE)})
    check_memory(fits, "cpu")
    too_many = CalibrationConfig().replace(**{"filter.particles": int(2 * free / BYTES_PER_PARTICLE)})
    with pytest.raises(ValueError, match=r"needs about [0-9.]+ GiB on cpu, [0-9.]+ GiB are free: lower filter"):
        check_memory(too_many, "cpu")


def test_an_sdf_grid_beyond_the_free_memory_is_refused():
    check_sdf_memory((100, 100, 100), 0.002, "box")
    with pytest.raises(ValueError, match="the SDF of box at sdf.resolution = 0.0005 m has 8e\\+12 nodes"):
        check_sdf_memory((20000, 20000, 20000), 0.0005, "box")


def test_a_long_sdf_build_stops_on_sigint():
    # (a child of a background job inherits SIGINT ignored; a terminal's process has Python's handler)
    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "from selfcal_core import se3\n"
            "from selfcal_core.environment import load_environment\n"
            "from selfcal_core.kernels import compute_sdf_grid\n"
            "env = load_environment([('table', se3.IDENTITY)])\n"
            "print('building', flush=True)\n"
            "compute_sdf_grid(env.mesh, env.mesh.bounds[0] - 0.05, 0.002, (600, 400, 400), 0.05, 'cpu',\n"
            "                 progress=lambda done, n: print(done, n, flush=True))\n"
            "print('finished', flush=True)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "building"
    line, stamps = p.stdout.readline(), []
    while line and len(stamps) < 3:  # (warp's banner) until three slabs of node planes are done
        if re.fullmatch(r"\d+ 600\n", line):
            stamps.append(time.monotonic())
        line = p.stdout.readline() if len(stamps) < 3 else line
    assert 0 < int(line.split()[0]) < 600, line
    interval = (stamps[-1] - stamps[0]) / 2  # s between two slabs' ends now; a slab takes ~threads x that
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    # within the slabs under way (one slab on each of two threads), not at the end of the build (~50
    # slabs): a bound at this machine's pace, which a loaded CI machine slowed 5-fold once
    assert time.monotonic() - t0 < max(5.0, 4 * interval) and "KeyboardInterrupt" in err and "finished" not in out
