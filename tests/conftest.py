import os
import tempfile

import pytest

# SDF/segmentation caches of the test session go to a temporary folder, never the user's cache.
_CACHE = tempfile.mkdtemp(prefix="selfcal-test-cache-")
os.environ["XDG_CACHE_HOME"] = _CACHE


@pytest.fixture(scope="session")
def cache_dir():
    return _CACHE
