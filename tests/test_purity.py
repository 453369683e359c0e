import pkgutil
import subprocess
import sys

import selfcal_core


def test_selfcal_core_imports_no_transport_or_logging_libraries():
    modules = [m.name for m in pkgutil.walk_packages(selfcal_core.__path__, "selfcal_core.")]
    assert len(modules) >= 8
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + "bad = [m for m in sys.modules if m.split('.')[0] in ('zenoh', 'mcap', 'rerun')]\n"
        + "print(bad); sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
