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


def test_public_names_resolve_and_the_filter_needs_only_numpy_and_warp():
    code = (
        "import sys\n"
        "import selfcal_core.particle_filter, selfcal_core.kernels, selfcal_core.sdf, selfcal_core.cloud\n"
        "heavy = [m for m in ('trimesh', 'pinocchio', 'coacd', 'manifold3d') if m in sys.modules]\n"
        "import selfcal_core\n"
        "missing = [n for n in selfcal_core.__all__ if getattr(selfcal_core, n, None) is None]\n"
        "print(heavy, missing); sys.exit(1 if heavy or missing else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_a_sweep_from_a_pack_needs_neither_the_bus_nor_the_wire_format():
    """`selfcal bench sweep --from PACK.npz` is for a GPU box with numpy, warp and trimesh alone:
    the command line builds, and the pack replay imports, with zenoh, mcap, protobuf, the
    Foxglove schemas, pinocchio and matplotlib blocked."""
    blocked = ("zenoh", "mcap", "google.protobuf", "foxglove_schemas_protobuf", "pinocchio", "matplotlib", "rerun")
    code = (
        "import sys\n"
        + "".join(f"sys.modules[{m!r}] = None\n" for m in blocked)
        + "from services.cli import build_parser\n"
        "a = build_parser().parse_args(['bench', 'sweep', '--param', 'sigma_p', '--from', 'p.npz'])\n"
        "from services.cli.bench_runs import pack_replay, sweep\n"
        "import selfcal_core.calibrate, selfcal_core.environment\n"
        "print(a.source)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "p.npz", out.stdout + out.stderr
