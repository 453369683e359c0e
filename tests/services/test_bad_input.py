"""Bad input, as users type it: each case is refused with exit status 2 and one line on stderr
that names what was wrong, never a traceback. The cases run through `selfcal`'s main() in one
child process (a fresh interpreter per case would take minutes)."""

import json
import subprocess
import sys

import pytest

PAIRS = "0 0 0 0 0 0".split()

# (arguments, a part of the one line)
CASES = [
    (["calibrate", "--driver", "franka", "--object", "table"], "needs --robot-ip IP"),
    (["calibrate", "--driver", "franka", "--robot-ip", "127.0.0.1"], "a real arm has no ground truth; give --initial-guess"),
    (["calibrate", "--driver", "franka", "--robot-ip", "127.0.0.1", "--initial-guess", "0", "0", "0", "0", "0", "0",
      "--true-pose", "0", "0", "0", "0", "0", "0"], "--true-pose is a simulated robot's"),
    (["calibrate", "--driver", "mujoco", "--robot-ip", "127.0.0.1"], "--robot-ip and --dry-run are for a real arm"),
    (["calibrate", "--set", "contact.source=camera"], "contact.source = 'camera': expected one of wrench, joint_torque"),
    (["calibrate", "--set", "franka.realtime=maybe"], "franka.realtime = 'maybe'"),
    (["sim-robot", "--object", "table", "--true-pose", "0", "0", "nan", "0", "0", "0"], "--true-pose"),
    (["calibrate", "--prior", "{dir}/missing.json"], "missing.json: [Errno 2] No such file"),
    (["calibrate", "--prior", "{dir}/bad.toml"], "bad.toml: Expecting value"),
    (["calibrate", "--prior", "{dir}/old_result.json"], "old_result.json: no estimate with a 6x6 covariance"),
    (["calibrate", "--prior", "{dir}/missing.json", "--initial-guess", "0", "0", "0", "0", "0", "0"],
     "--prior and --initial-guess both say where to start"),
    (["calibrate", "--particles", "abc"], "argument --particles: invalid int value"),
    (["calibrate", "--particles", "0"], "filter.particles = 0"),
    (["calibrate", "--particles", "1000000000"], "lower filter.particles"),
    (["calibrate", "--set", "sdf.resolution=0.0001"], "sdf.resolution = 0.0001: expected 0.0005 to 0.05 m"),
    (["calibrate", "--set", "sdf.resolution=0.0005"], "raise sdf.resolution"),
    (["calibrate", "--config", "{dir}"], "is a directory: expected a TOML file"),
    (["calibrate", "--config", "{dir}/missing.toml"], "does not exist"),
    (["calibrate", "--config", "{dir}/bad.toml"], "is not valid TOML"),
    (["calibrate", "--config", "{dir}/garbage.stl"], "is not text"),
    (["calibrate", "--initial-error", "1000", "100"], "initial_error_trans = 1000.0"),
    (["calibrate", "--initial-error", "0.1", "-1"], "initial_error_rot = -1.0"),
    (["calibrate", "--initial-error", "0.1"], "argument --initial-error: expected 2 arguments"),
    (["calibrate", "--initial-guess", "nan", "0", "0", "0", "0", "0"], "--initial-guess needs 6 finite numbers"),
    (["calibrate", "--ee-pose", "0", "0", "x", "0", "0", "0"], "--ee-pose needs 6 finite numbers"),
    (["calibrate", "--ee-mesh", "{dir}/missing.stl"], "robot.ee_mesh: mesh file"),
    (["calibrate", "--ee-link", "nope"], "robot.ee_frame: 'nope' is not a frame"),
    (["calibrate", "--robot", "ur5", "--set", "robot.ee_links=[\"panda_hand\"]"],
     "robot.ee_links: 'panda_hand' is not a link"),
    (["calibrate", "--true-pose", "nan", "0", "0.7", "0", "0", "0"], "--true-pose needs 6 finite"),
    (["calibrate", "--true-pose", "-4", "0", "0.7", "0", "0", "0"], "cannot reach"),
    (["calibrate", "--true-pose", "0", "0", "0.73", "0", "0", "0"], "is inside table"),
    (["calibrate", "--driver", "nope"], "argument --driver: invalid choice: 'nope'"),
    (["calibrate", "--device", "tpu"], "device = 'tpu'"),
    (["calibrate", "--max-actions", "0"], "max_actions = 0"),
    (["calibrate", "--seed", "-1"], "--seed -1: expected an integer >= 0"),
    (["calibrate", "--seed", "x"], "argument --seed: invalid int value"),
    (["calibrate", "--set", "noequals"], "expected KEY=VALUE"),
    (["calibrate", "--set", "filter.particles=abc"], "filter.particles = 'abc': expected an integer"),
    (["calibrate", "--set", "max_actions=1.5"], "max_actions = 1.5: expected an integer"),
    (["calibrate", "--set", "filter.sigma_p=nan"], "filter.sigma_p = nan"),
    (["calibrate", "--set", "filter.sigma_p=-1"], "filter.sigma_p = -1"),
    (["calibrate", "--set", "filter.nope=1"], "unknown configuration key 'filter.nope'"),
    (["calibrate", "--set", "actions.strategy=nope"], "actions.strategy = 'nope'"),
    (["calibrate", "--set", "actions.rate_among=0"], "actions.rate_among = 0"),
    (["calibrate", "--set", "convergence.consecutive=0"], "convergence.consecutive = 0"),
    (["calibrate", "--object", "sofa"], "not a built-in object"),
    (["calibrate", "--object", "{dir}/missing.stl", "--true-pose", *PAIRS], "does not exist"),
    (["calibrate", "--object", "{dir}/garbage.stl", "--true-pose", *PAIRS], "is not a valid .stl file"),
    (["calibrate", "--object", "{dir}/zero.stl", "--true-pose", *PAIRS], "holds no triangles"),
    (["calibrate", "--object", "{dir}/mesh.xyz", "--true-pose", *PAIRS], ".xyz is not a mesh format"),
    (["calibrate", "--object", "{dir}/open.obj", "--true-pose", *PAIRS], "open.obj"),
    (["calibrate", "--object", "{dir}/broken.obj", "--true-pose", *PAIRS], "broken.obj"),
    (["calibrate", "--object", "{dir}/millimetres.stl", "--true-pose", *PAIRS], "selfcal reads metres"),
    (["calibrate", "--object", "{dir}/desk.stl"], "needs --true-pose"),
    (["calibrate", "--object", "{dir}/cell.toml"], "a scene file with robot_base"),
    (["calibrate", "--object", "{dir}/bad_cell.toml"], "bad_cell.toml': object 1: no pose"),
    (["calibrate", "--rerun", "bogus"], "expected save:PATH, spawn or connect:ADDR"),
    (["calibrate", "--render", "{dir}/frames"], "--render needs --driver mujoco"),
    (["calibrate", "--out", "/proc/selfcal-nope/run"], "/proc/selfcal-nope"),
    (["replay", "{dir}/missing.mcap"], "no such file"),
    (["replay", "{dir}/three.mcap"], "not a readable MCAP file"),
    (["replay", "{dir}/text.mcap"], "not a readable MCAP file"),
    (["replay", "{dir}"], "a directory, not a recording"),
    (["view", "{dir}/three.mcap", "--save", "{dir}/x.rrd"], "not a readable MCAP file"),
    (["view", "{dir}/three.mcap"], "one of the arguments --save --spawn --connect --serve is required"),
    (["report", "{dir}/missing.mcap"], "no such file"),
    (["launch", "--role", "nope"], "--role nope: unknown nope"),
    (["launch", "--zenoh-config", "{dir}/missing.json5", "--out", "{dir}/l1"], "--zenoh-config"),
    (["launch", "--zenoh-credentials", "{dir}/missing.txt", "--out", "{dir}/l2"], "--zenoh-credentials"),
    (["launch", "--mode", "satellite"], "argument --mode: invalid choice"),
    (["launch", "--mode", "peer", "--out", "{dir}/l3"], "--mode peer without --connect: this launcher is its"),
    (["service", "nope", "--spec", "{dir}/spec.json"], "unknown service 'nope'"),
    (["service", "estimator", "--spec", "{dir}/spec.json"], "not a run spec"),
    (["service", "estimator", "--spec", "{dir}/none.json"], "not a run spec"),
    (["service", "estimator"], "the following arguments are required: --spec"),
    (["bench", "sweep", "--param", "nope"], "--param 'nope'"),
    (["bench", "sweep", "--param", "filter.nope=1,2"], "unknown configuration key 'filter.nope'"),
    (["bench", "sweep"], "--param NAME[=V1,V2,...] is required"),
    (["bench", "accuracy", "--seeds", "0", "--out", "{dir}/b1"], "expected both >= 1"),
    (["bench", "accuracy", "--jobs", "0", "--out", "{dir}/b2"], "expected both >= 1"),
    (["config", "show", "--set", "filter.nope=1"], "unknown configuration key 'filter.nope'"),
    (["config", "nope"], "invalid choice: 'nope'"),
    (["nope"], "invalid choice: 'nope'"),
]

RUNNER = """
import contextlib, io, json, sys
from services.cli import main
out = []
for args in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(args)
        except SystemExit as exc:
            rc = exc.code
    out.append([rc, err.getvalue()])
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def answers(tmp_path_factory):
    import trimesh

    d = tmp_path_factory.mktemp("bad")
    (d / "bad.toml").write_text("[filter\nparticles = 3")
    (d / "cell.toml").write_text('[[object]]\nbox = [0.5, 0.5, 0.5]\npose = [0, 0, 0.25, 0, 0, 0]\n')
    (d / "bad_cell.toml").write_text('[[object]]\nmesh = "table"\n')
    (d / "spec.json").write_text("not json")
    (d / "old_result.json").write_text(json.dumps({"estimate": {"xyz": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}}))
    (d / "three.mcap").write_bytes(b"\x89MC")
    (d / "text.mcap").write_text("hello\n")
    (d / "garbage.stl").write_bytes(bytes(range(256)) * 12)
    (d / "zero.stl").write_bytes(b"")
    (d / "mesh.xyz").write_text("0 0 0\n")
    (d / "open.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (d / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    trimesh.creation.box(extents=(1000.0, 600.0, 50.0)).export(d / "millimetres.stl")
    trimesh.creation.box(extents=(1.0, 0.6, 0.05)).export(d / "desk.stl")
    cases = [[a.replace("{dir}", str(d)) for a in args] for args, _ in CASES]
    p = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(cases)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_there_are_forty_cases_and_more():
    assert len(CASES) >= 40 and len({tuple(a) for a, _ in CASES}) == len(CASES)


@pytest.mark.parametrize("i", range(len(CASES)), ids=[" ".join(a)[:50] for a, _ in CASES])
def test_bad_input_gives_one_line_and_exit_2(answers, i):
    args, expected = CASES[i]
    rc, err = answers[i]
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2, (args, rc, err)
    assert len(lines) == 1 and expected in lines[0] and lines[0].startswith("selfcal"), (args, err)
    assert "Traceback" not in err
