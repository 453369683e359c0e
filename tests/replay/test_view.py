"""`selfcal view`: a recorded run as a Rerun file that `rerun rrd verify` accepts, read back with
rerun.chunk.RrdReader: the entities and archetypes of replay/view.py with plausible contents."""

import json
import shutil
import subprocess
import sys

import numpy as np
import psutil
import pytest
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

from replay import read_recording
from replay.view import residual_colors
from selfcal_core.config import CalibrationConfig
from selfcal_core.robot import RobotModel
from services.wire import codec

pytestmark = pytest.mark.slow


def columns(path):
    """{entity path: {column name: per-row values in action order}} of every chunk (static rows
    first; the timestamp timelines left out)."""
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in chunk.timeline_names and n != "rerun.controls.RowId"]
        action = batch.column("action").to_pylist() if "action" in chunk.timeline_names else [-1] * batch.num_rows
        for i in range(batch.num_rows):
            rows.setdefault(chunk.entity_path, []).append((action[i], {n: batch.column(n)[i].as_py() for n in names}))
    out = {}
    for entity, rs in rows.items():
        for _, values in sorted(rs, key=lambda r: r[0]):
            for name, v in values.items():
                if v is not None:
                    out.setdefault(entity, {}).setdefault(name, []).append(v)
    return out


def filter_estimate(result):
    """xyz (3,) of the filter's last estimate: result.json's, before any refinement."""
    refinement = result.get("refinement")
    return (refinement["filter_estimate"] if refinement else result["estimate"])["xyz"]


def test_view_writes_a_verified_rrd_with_the_run_in_it(launched_run, tmp_path):
    out, _, _ = launched_run
    rrd = tmp_path / "run.rrd"
    p = subprocess.run([sys.executable, "-m", "services.cli", "view", str(out / "run.mcap"), "--save", str(rrd)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "4 actions" in p.stdout
    verify = subprocess.run([shutil.which("rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True,
                            timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr

    result = json.loads((out / "result.json").read_text())
    c = columns(rrd)
    assert c["/__properties"]["RecordingInfo:name"] == [["run"]]  # the run id, in the viewer's source list
    env = c["/world/environment"]
    assert len(env["Mesh3D:vertex_positions"][0]) > 8 and len(env["Mesh3D:triangle_indices"][0]) > 12
    # the estimate: the prior, then the filter's after each action, the last one result.json's
    # (the start of its refinement, when refined)
    est = [np.ravel(x) for x in c["/world/estimate"]["Transform3D:translation"]]
    assert len(est) == 5
    np.testing.assert_allclose(est[-1], filter_estimate(result), atol=1e-6)
    np.testing.assert_allclose(np.ravel(c["/world/truth"]["Transform3D:translation"][0]), result["truth"]["xyz"],
                               atol=1e-6)
    # the particle cloud: min(2000, M = 3000) particles per action, near the estimate
    clouds = c["/world/particles"]["Points3D:positions"]
    assert [len(x) for x in clouds] == [2000] * 4
    assert np.linalg.norm(np.mean(clouds[-1], axis=0) - est[-1]) < 0.1
    # contact events: one point per event, green where not in contact, the contacts coloured by
    # the residual the estimator recorded for them
    contacts = c["/world/estimate/contacts"]
    assert [len(x) for x in contacts["Points3D:positions"]] == [h["events"] for h in result["history"]]
    green = [sum(1 for col in row if col == 0x28C846FF) for row in contacts["Points3D:colors"]]
    assert green == [h["events"] - h["contacts"] for h in result["history"]]
    rec = read_recording(str(out / "run.mcap"))
    last = codec.cloud_fields(PointCloud.FromString(
        [d for t, _, d in rec.messages if t == "estimator/contacts"][-1]))
    mine = (last["action"] == 4) & (last["contact"] == 1)
    expected = [int.from_bytes(bytes([*rgb, 255]), "big") for rgb in residual_colors(1e-3 * last["residual_mm"][mine])]
    assert [col for col in contacts["Points3D:colors"][-1] if col != 0x28C846FF] == expected
    assert len(c["/world/plan/reference"]["Arrows3D:vectors"]) == 4
    # the candidates weighed for each action, the chosen one white: the command's candidate
    recorded = {}
    for t, _, d in rec.messages:
        if t == "planner/candidates":
            f = codec.cloud_fields(PointCloud.FromString(d))
            recorded[int(f["action"][0])] = f
    cands = c["/world/candidates"]
    assert sorted(recorded) == [1, 2, 3, 4] and len(cands["Points3D:positions"]) == 4
    for k, pos, col in zip(sorted(recorded), cands["Points3D:positions"], cands["Points3D:colors"]):
        f = recorded[k]
        assert len(pos) == np.sum(f["state"] >= 1) > 10
        white = [i for i, x in enumerate(col) if x == 0xFFFFFFFF]
        chosen = int(np.flatnonzero(f["state"] == 3)[0])
        assert len(white) == 1 and chosen == rec.commands[k].candidate
        np.testing.assert_allclose(pos[white[0]], [f[a][chosen] for a in "xyz"], atol=1e-6)
    # the arm: each link's mesh, at the last event of every action, at the estimate and the truth
    robot = RobotModel.load(CalibrationConfig().robot)
    for _, name, mesh in robot.link_meshes:
        for root in ("/world/estimate", "/world/truth"):
            link = c[f"{root}/robot/{name}"]
            assert len(link["Mesh3D:vertex_positions"][0]) == len(mesh.vertices)
            # one on the action timeline per action, one more from each robot/links message (the
            # kinematic driver's: at each action's last event) on the time timeline
            assert len(link["Transform3D:translation"]) == 8
    q_last = codec.decode_events(rec.events[4], robot.nq).q[-1]
    np.testing.assert_allclose(np.ravel(c[f"/world/estimate/robot/{robot.config.ee_frame}"]["Transform3D:translation"][-1]),
                               robot.fk(q_last)[:3], atol=1e-6)
    # laid out: the 3D view of the world, large, the plots beside it
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    views, shares = {}, []
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            views[batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]] = \
                batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]
        if "ContainerBlueprint:col_shares" in batch.schema.names:
            shares += batch.column("ContainerBlueprint:col_shares").to_pylist()
    assert views == {"world": "3D", "plots/error": "TimeSeries", "plots/sigma_scale": "TimeSeries",
                     "plots/criteria": "TimeSeries", "plots/contacts": "TimeSeries"}
    assert [3.0, 1.0] in shares
    timelines = [chunk.to_record_batch().column("TimePanelBlueprint:timeline").to_pylist()
                 for chunk in reader.stream(store=reader.blueprints()[0])
                 if "TimePanelBlueprint:timeline" in chunk.to_record_batch().schema.names]
    assert timelines == [[["action"]]]  # opens on the action timeline
    errors = c["/plots/error/translation_cm"]["Scalars:scalars"]
    np.testing.assert_allclose(np.ravel(errors)[-1], 100 * result["history"][-1]["translation_error_m"], rtol=1e-6)
    sigma = np.ravel(c["/plots/sigma_scale"]["Scalars:scalars"]).tolist()
    assert sigma == [h["sigma_scale"] for h in result["history"]]
    assert len(c["/plots/criteria/consistent"]["Scalars:scalars"]) == 4


def test_calibrate_streams_the_same_entities_with_rerun_save(tmp_path):
    rrd = tmp_path / "cal.rrd"
    p = subprocess.run([sys.executable, "-m", "services.cli", "calibrate", "--object", "table", "--seed", "3",
                        "--particles", "3000", "--set", "sdf.resolution=0.004", "--max-actions", "3", "--rerun",
                        f"save:{rrd}", "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=600)
    assert p.returncode == 3, p.stdout[-2000:] + p.stderr[-2000:]  # 3 actions: not converged
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    c = columns(rrd)
    est = [np.ravel(x) for x in c["/world/estimate"]["Transform3D:translation"]]
    assert len(est) == 4  # the prior and three actions
    np.testing.assert_allclose(est[-1], filter_estimate(result), atol=1e-6)
    assert [len(x) for x in c["/world/particles"]["Points3D:positions"]] == [2000] * 3
    assert [len(x) for x in c["/world/estimate/contacts"]["Points3D:positions"]] == [
        h["events"] for h in result["history"] if h["events"]]


def test_rerun_flag_is_checked():
    p = subprocess.run([sys.executable, "-m", "services.cli", "calibrate", "--rerun", "sav:/tmp/x.rrd"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "expected save:PATH, spawn or connect:ADDR" in p.stderr


def test_rerun_imports_the_raw_recording_with_the_foxglove_topics_as_3d(launched_run):
    from rerun.chunk import McapReader

    out, _, _ = launched_run
    components = {}
    for chunk in McapReader(str(out / "run.mcap")).stream():
        names = chunk.to_record_batch().schema.names
        components.setdefault(chunk.entity_path.rsplit("/", 2)[-2] + "/" + chunk.entity_path.rsplit("/", 1)[-1],
                              set()).update(names)
    assert {"Transform3D:translation", "Transform3D:quaternion"} <= components["estimator/tf"]
    assert "Points3D:positions" in components["estimator/particles"]
    assert "selfcal.v1.Estimate:message" in components["estimator/estimate"]
    assert "selfcal.v1.ContactEvents:message" in components["contact/events"]


def test_rerun_converts_the_raw_recording_to_a_file_that_verifies(launched_run, tmp_path):
    """Rerun's own MCAP importer: its .rrd passes `rerun rrd verify` (a particle cloud whose pose
    had an orientation and no position failed it, once per message)."""
    out, _, _ = launched_run
    rerun = shutil.which("rerun")
    p = subprocess.run([rerun, "mcap", "convert", str(out / "run.mcap"), "-o", str(tmp_path / "raw.rrd")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    verify = subprocess.run([rerun, "rrd", "verify", str(tmp_path / "raw.rrd")], capture_output=True, text=True,
                            timeout=300)
    assert verify.returncode == 0 and "Failed" not in verify.stdout + verify.stderr, verify.stdout + verify.stderr


def test_spawn_without_a_display_says_so_in_one_line(tmp_path):
    """Without a display a spawned viewer dies and the stream times out in a traceback: both ways
    in refuse first, in one line that names the way that works."""
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, "-m", "services.cli", "view", str(tmp_path / "run.mcap"), "--spawn"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert [ln for ln in p.stderr.splitlines() if ln.startswith("selfcal")] == [p.stderr.strip().splitlines()[-1]]
    assert "no display" in p.stderr and "--serve" in p.stderr
    p = subprocess.run([sys.executable, "-m", "services.cli", "calibrate", "--rerun", "spawn", "--out",
                        str(tmp_path / "run")], capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 2 and "no display" in p.stderr and "--serve" in p.stderr, p.stderr
    assert not (tmp_path / "run").exists()  # refused before any work


def test_serve_gives_the_web_viewer_and_ends_on_ctrl_c(launched_run):
    import re
    import signal
    import socket
    import urllib.request

    out, _, _ = launched_run
    with socket.socket() as s:  # a free port on the loopback
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "view", str(out / "run.mcap"), "--serve",
                          "--web-port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines = []
        for line in p.stdout:
            lines.append(line)
            if "web viewer is at" in line:
                break
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S*)", lines[-1]).group(1)
        assert f":{port}/" in url and "url=rerun+http://127.0.0.1:" in url
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        # the URL names the one gRPC server the run was logged to: a second serve_grpc once
        # started an empty server beside it, and the viewer showed a recording of 0 rows
        grpc = int(re.search(r"url=rerun\+http://127\.0\.0\.1:(\d+)/proxy", url).group(1))
        listening = {c.laddr.port for c in psutil.Process(p.pid).net_connections("tcp") if c.status == "LISTEN"}
        assert listening == {port, grpc}, listening
        busy = subprocess.run([sys.executable, "-m", "services.cli", "view", str(out / "run.mcap"), "--serve",
                               "--web-port", str(port)], capture_output=True, text=True, timeout=120)
        assert busy.returncode == 2 and busy.stderr.strip() == \
            f"selfcal view: --web-port {port}: the port is in use; give a free one", busy.stderr
    finally:
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=60)
    assert rc == 0 and "4 actions" in "".join(lines)
