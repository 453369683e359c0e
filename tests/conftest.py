import os
import shutil
import subprocess
import tempfile

import pytest

# as every selfcal process has it (services/__init__.py), for the tests that run the core in process
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# SDF/segmentation (and warp's kernel) caches of the test session go to a temporary folder, never
# the user's cache; pytest-xdist's workers share the controller's (the writes are atomic): what
# one worker built or compiled the other reads
_CACHE = os.environ.get("SELFCAL_TEST_CACHE") or tempfile.mkdtemp(prefix="selfcal-test-cache-")
os.environ["SELFCAL_TEST_CACHE"] = os.environ["XDG_CACHE_HOME"] = _CACHE
# Rerun keeps its analytics settings and id under the XDG config/data dirs: a fresh temporary
# home per test session, with analytics off, never the user's
_HOME = os.environ.get("SELFCAL_TEST_HOME") or tempfile.mkdtemp(prefix="selfcal-test-home-")
os.environ["SELFCAL_TEST_HOME"] = _HOME
os.environ["XDG_CONFIG_HOME"] = os.path.join(_HOME, "config")
os.environ["XDG_DATA_HOME"] = os.path.join(_HOME, "data")
if shutil.which("rerun"):
    subprocess.run(["rerun", "analytics", "disable"], capture_output=True, timeout=60)


@pytest.fixture(scope="session")
def cache_dir():
    return _CACHE


@pytest.fixture(scope="session")
def launched_run(tmp_path_factory):
    """One `selfcal launch` (kinematic, M = 3000, 4 actions, six processes): its output folder,
    printed log and the launcher's pid. Shared by the pipeline and the replay tests."""
    import subprocess
    import sys

    from tests.launching import finish

    out = tmp_path_factory.mktemp("launched") / "run"
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "launch", "--object", "table", "--seed", "2",
                          "--particles", "3000", "--set", "sdf.resolution=0.004", "--max-actions", "4", "--out",
                          str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log = finish(p, out, 600)
    assert p.returncode == 3, log  # ran its 4 actions without converging
    return out, log, p.pid


def pytest_collection_modifyitems(items):
    """Under pytest-xdist (-n, --dist loadgroup): each file's tests go to one worker, in their
    order (a module's fixtures are made once, and the Franka tests share franky-sim's fixed
    port), and the files whose tests share the launched run to one worker, which launches it
    once."""
    launched = {item.path for item in items if "launched_run" in getattr(item, "fixturenames", ())}
    for item in items:
        item.add_marker(pytest.mark.xdist_group("launched_run" if item.path in launched else str(item.path)))
