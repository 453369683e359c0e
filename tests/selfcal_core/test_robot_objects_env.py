import os

import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.config import ROBOT_PRESETS, ConfigError, RobotConfig, load_config
from selfcal_core.environment import load_environment, load_mesh_file
from selfcal_core.objects import BUILTIN_OBJECTS
from selfcal_core.robot import RobotModel, urdf_root_link


@pytest.fixture(scope="module")
def panda():
    return RobotModel.load(RobotConfig())


def test_fk_ik_roundtrip_and_limits(panda):
    from selfcal_core.robot import IK_LIMIT_MARGIN

    rng = np.random.default_rng(0)
    solved = 0
    for _ in range(20):
        q = rng.uniform(panda.q_lower, panda.q_upper)
        T = panda.fk(q)
        q_ik = panda.ik(T)
        if q_ik is not None:
            solved += 1
            # inside the limits by the margin: a plan at a limit presses the joint on its stop
            assert np.all(q_ik >= panda.q_lower + IK_LIMIT_MARGIN - 1e-9)
            assert np.all(q_ik <= panda.q_upper - IK_LIMIT_MARGIN + 1e-9)
            np.testing.assert_allclose(panda.fk(q_ik)[:3], T[:3], atol=1e-4)
            assert se3.geodesic_angle(panda.fk(q_ik)[3:], T[3:]) < 1e-4
    assert solved >= 16
    assert panda.ik(se3.pose_from_xyz_rpy([3.0, 0, 0, 0, 0, 0])) is None  # 3 m away: unreachable


def test_ik_gives_up_a_seed_that_stalls(panda, monkeypatch):
    """Out of reach the error stops shrinking at once: each seed ends after about IK_STALL
    iterations, not after all of `iters` (the planner asks for many such poses)."""
    import pinocchio as pin

    from selfcal_core.robot import IK_STALL

    calls = []
    fk = pin.framesForwardKinematics
    monkeypatch.setattr(pin, "framesForwardKinematics", lambda *a: calls.append(1) or fk(*a))
    assert panda.ik(se3.pose_from_xyz_rpy([3.0, 0, 0, 0, 0, 0]), restarts=6, iters=80) is None
    assert len(calls) <= 7 * (3 * IK_STALL)  # 7 seeds; 7 * 80 without giving up


def test_reach_sphere_holds_every_tip_and_is_tighter_than_about_the_base(panda):
    from selfcal_core.calibrate import reach_radius, reach_sphere

    centre, radius = reach_sphere(panda)
    assert centre[0] == centre[1] == 0.0 and 0.2 < centre[2] < 0.5  # about the Panda's shoulder (0.333 m)
    q = np.random.default_rng(5).uniform(panda.q_lower, panda.q_upper, size=(2000, panda.nq))
    tips = se3.transform_points(panda.fk(q), panda.tip_ee)
    assert np.linalg.norm(tips - centre, axis=1).max() <= radius * 1.02
    assert radius < 0.85 * reach_radius(panda)


def test_fk_batched_matches_single(panda):
    q = np.random.default_rng(1).uniform(panda.q_lower, panda.q_upper, size=(5, panda.nq))
    np.testing.assert_allclose(panda.fk(q), np.stack([panda.fk(x) for x in q]))


def test_ee_cloud_lies_on_the_closed_hand(panda):
    cloud = panda.cloud
    assert cloud.points.shape == (600, 3)
    assert panda.ee_mesh.is_watertight
    _, dist, _ = trimesh.proximity.closest_point(panda.ee_mesh, cloud.points.astype(np.float64))
    assert dist.max() < 1e-5
    # evenly spread: nearest-neighbour spacing varies little
    d = np.linalg.norm(cloud.points[:, None] - cloud.points[None], axis=2) + np.eye(600)
    nn = d.min(axis=1)
    assert nn.min() > 0.3 * np.median(nn)
    # the finger tips (z ~ 0.113 m in panda_hand) are part of the cloud
    assert cloud.points[:, 2].max() > 0.11
    # clusters partition the points and their spheres cover their members
    idx = np.concatenate([np.arange(s, s + c) for s, c in zip(cloud.cluster_start, cloud.cluster_count)])
    np.testing.assert_array_equal(np.sort(idx), np.arange(600))
    for s, c, ctr, r in zip(cloud.cluster_start, cloud.cluster_count, cloud.cluster_center, cloud.cluster_radius):
        assert np.linalg.norm(cloud.points[s:s + c] - ctr, axis=1).max() <= r
    assert np.linalg.norm(cloud.points - cloud.center, axis=1).max() <= cloud.radius


def test_robot_config_errors_name_the_value(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.urdf"):
        RobotModel.load(RobotConfig(urdf=str(tmp_path / "nope.urdf")))
    with pytest.raises(ValueError, match="'no_such_frame'"):
        RobotModel.load(RobotConfig(ee_frame="no_such_frame"))
    with pytest.raises(ConfigError, match="robot.ee_points = 3"):
        RobotConfig(ee_points=3)


def ur5_config(**overrides):
    return load_config(None, {**ROBOT_PRESETS["ur5"], **overrides})


def _calibrate_the_table(cfg, seed=1, source="table", touched=None, driver="kinematic"):
    """result.json's dict of a calibration of the table (or another built-in object or scene)
    with the kinematic (or another) driver, from a guess drawn in the config's initial-error box
    (as `selfcal calibrate --seed 1` draws it). touched: a list that gets the world point of
    every contact."""
    from selfcal_core.calibrate import prepare, run_calibration
    from selfcal_core.drivers import DriverContext, make_driver
    from selfcal_core.scene import load_scene

    scene = load_scene(source)
    env, T_true = scene.env, scene.T_world_base_default
    robot = RobotModel.load(cfg.robot)
    e = np.array([cfg.initial_error_trans] * 3 + [cfg.initial_error_rot] * 3)
    T_guess = se3.compose(T_true, se3.pose_from_xyz_rpy(np.random.default_rng(seed).uniform(-1.0, 1.0, 6) * e))
    driver = make_driver(driver, DriverContext(robot, env, cfg, seed, T_true))
    if touched is not None:
        execute = driver.execute

        def recorded(cmd):
            events = execute(cmd)
            tips = se3.transform_points(robot.fk(events.q[events.contact.astype(bool)]), robot.tip_ee)
            touched.extend(se3.transform_points(T_true, tips))
            return events
        driver.execute = recorded
    return run_calibration(prepare(cfg, env, robot, T_guess), driver, T_guess, seed, T_true)


def test_the_ur5_preset_has_its_gripper_as_the_hand_and_points_it_down_at_home():
    robot = RobotModel.load(ur5_config().robot)
    assert robot.nq == 6 and urdf_root_link(robot.config) == "world"
    # the two fingers (5 cm boxes, 6 cm out along tool0's z: wrist_3_link's y) lead; the wrist's
    # last link, behind them, is part of the hand its sensor feels
    np.testing.assert_allclose(robot.tip_ee, [0.0, 0.0823 + 0.06, 0.0], atol=1e-6)
    assert robot.ee_mesh.is_watertight and robot.sensed_links == {"wrist_3_link", "ee_link", "tool0"}
    pts = robot.cloud.points
    fingers = pts[:, 1] > 0.0823 + 0.0125
    assert fingers.any() and np.all(np.abs(np.abs(pts[fingers, 0]) - 0.03) <= 0.0025 + 1e-6)
    assert (pts[:, 1] < 0.07).sum() > 100  # the wrist
    M_home = se3.as_matrix(robot.T_base_home)
    np.testing.assert_allclose(M_home[:3, 3] + 0.0823 * M_home[:3, 1], [0.35, 0.15, 0.45], atol=1e-3)  # tool0
    np.testing.assert_allclose(M_home[:3, 1], [0.0, 0.0, -1.0], atol=1e-3)
    # the middle of the table's top (its default placement: z = 0 in the base frame) within reach
    top = se3.compose(se3.pose([0.6, 0.3, 0.1], [0, 0, 0, 1]), se3.pose_from_xyz_rpy([0, 0, 0, np.pi, 0, 0]))
    q = robot.ik(top, robot.q_neutral)
    assert q is not None
    np.testing.assert_allclose(se3.as_matrix(robot.fk(q)), se3.as_matrix(top), atol=1e-4)


def test_the_xarm7_preset_carries_the_probe_on_its_flange_and_points_it_down_at_home():
    robot = RobotModel.load(load_config(None, ROBOT_PRESETS["xarm7"]).robot)
    assert robot.nq == 7 and robot.tool_mesh is not None
    np.testing.assert_allclose(robot.tip_ee, [0.0, 0.0, 0.13], atol=1e-3)  # the ball's far end, 13 cm out
    tip_home = se3.transform_points(robot.T_base_home, robot.tip_ee)
    np.testing.assert_allclose(tip_home, [0.35, 0.15, 0.45], atol=2e-3)
    np.testing.assert_allclose(se3.as_matrix(robot.T_base_home)[:3, 2], [0.0, 0.0, -1.0], atol=2e-3)


def test_a_continuous_joint_is_one_angle_within_its_limits_and_a_floating_one_is_refused(tmp_path):
    """URDF's continuous joints (Kinova's wrists) get one coordinate, not cos and sin, within
    their <limit> or +-2 pi; relative mesh paths resolve against the file, from anywhere."""
    from selfcal_core.robot import urdf_text

    trimesh.creation.box(extents=(0.05, 0.05, 0.2)).export(tmp_path / "link.stl")
    (tmp_path / "sub").mkdir()
    joint = '<joint name="j{k}" type="{kind}"><parent link="l{p}"/><child link="l{k}"/>' \
            '<origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>{limit}</joint>'
    link = '<link name="l{k}"><collision><geometry><mesh filename="../link.stl"/></geometry></collision>' \
           '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>'

    def arm(kinds):
        body = link.format(k=0) + "".join(
            link.format(k=k + 1) + joint.format(k=k + 1, p=k, kind=kind, limit=limit)
            for k, (kind, limit) in enumerate(kinds))
        path = tmp_path / "sub" / f"arm{len(kinds)}.urdf"
        path.write_text(f'<robot name="arm">{body}</robot>')
        return str(path)

    path = arm([("continuous", ""), ("continuous", '<limit lower="-3" upper="3" effort="10" velocity="1"/>'),
                ("revolute", '<limit lower="-1" upper="1" effort="10" velocity="1"/>')])
    assert 'type="continuous"' not in urdf_text(path) and str(tmp_path / "sub" / "../link.stl") in urdf_text(path)
    cfg = load_config(None, {"robot.urdf": path, "robot.ee_frame": "l3", "robot.ee_links": ["l3"],
                             "robot.locked_joints": {}, "robot.q_home": [0.0, 0.0, 0.0]})
    robot = RobotModel.load(cfg.robot)
    assert robot.nq == robot.model.nv == 3
    np.testing.assert_allclose(robot.model.lowerPositionLimit, [-2 * np.pi, -3.0, -1.0])
    np.testing.assert_allclose(robot.model.upperPositionLimit, [2 * np.pi, 3.0, 1.0])
    floating = arm([("floating", ""), ("revolute", '<limit lower="-1" upper="1" effort="10" velocity="1"/>')])
    with pytest.raises(ValueError, match=r"arm2.urdf'.*8 joint coordinates for 7 velocities.*no floating"):
        RobotModel.load(load_config(None, {"robot.urdf": floating, "robot.ee_frame": "l2", "robot.ee_links": ["l2"],
                                           "robot.locked_joints": {}, "robot.q_home": []}).robot)


# a 4 x 2 x 1 box in centimetres, as a Collada file gives it (the Kinova's meshes are Collada)
COLLADA_BOX = """<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit name="centimeter" meter="0.01"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries><geometry id="box"><mesh>
    <source id="pos"><float_array id="pos-array" count="24">0 0 0 4 0 0 4 2 0 0 2 0 0 0 1 4 0 1 4 2 1 0 2 1</float_array>
      <technique_common><accessor source="#pos-array" count="8" stride="3">
        <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
      </accessor></technique_common></source>
    <vertices id="vtx"><input semantic="POSITION" source="#pos"/></vertices>
    <triangles count="12"><input semantic="VERTEX" source="#vtx" offset="0"/>
      <p>0 2 1 0 3 2 4 5 6 4 6 7 0 1 5 0 5 4 1 2 6 1 6 5 2 3 7 2 7 6 3 0 4 3 4 7</p></triangles>
  </mesh></geometry></library_geometries>
  <library_visual_scenes><visual_scene id="scene"><node id="n"><instance_geometry url="#box"/></node>
  </visual_scene></library_visual_scenes>
  <scene><instance_visual_scene url="#scene"/></scene>
</COLLADA>
"""


def test_a_collada_mesh_is_read_as_its_stl_in_metres_by_every_reader(tmp_path, monkeypatch):
    """A package:// Collada mesh becomes one cached STL in metres (its <unit>), which pinocchio,
    trimesh and MuJoCo then read alike; a broken one is refused naming the file."""
    from selfcal_core.robot import readable_mesh, urdf_text

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    (tmp_path / "pkg" / "meshes").mkdir(parents=True)
    (tmp_path / "pkg" / "meshes" / "box.dae").write_text(COLLADA_BOX)
    urdf = tmp_path / "box.urdf"
    urdf.write_text(
        '<robot name="box"><link name="base"/><link name="hand"><collision><geometry>'
        '<mesh filename="package://pkg/meshes/box.dae"/></geometry></collision><inertial><mass value="1"/>'
        '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>'
        '<joint name="j1" type="revolute"><parent link="base"/><child link="hand"/><axis xyz="0 0 1"/>'
        '<limit lower="-1" upper="1" effort="10" velocity="1"/></joint></robot>')
    text = urdf_text(str(urdf), [str(tmp_path)])
    stl = readable_mesh(str(tmp_path / "pkg" / "meshes" / "box.dae"))
    assert stl.endswith(".stl") and stl.startswith(str(tmp_path / "cache")) and f'filename="{stl}"' in text
    made = os.stat(stl).st_mtime_ns
    assert readable_mesh(str(tmp_path / "pkg" / "meshes" / "box.dae")) == stl and os.stat(stl).st_mtime_ns == made
    np.testing.assert_allclose(trimesh.load(stl, force="mesh").bounds, [[0, 0, 0], [0.04, 0.02, 0.01]], atol=1e-7)
    robot = RobotModel.load(load_config(None, {"robot.urdf": str(urdf), "robot.package_dirs": [str(tmp_path)],
                                               "robot.ee_frame": "hand", "robot.ee_links": ["hand"],
                                               "robot.locked_joints": {}, "robot.q_home": [0.0]}).robot)
    np.testing.assert_allclose(robot.ee_mesh.bounds, [[0, 0, 0], [0.04, 0.02, 0.01]], atol=1e-7)
    (tmp_path / "pkg" / "meshes" / "bad.dae").write_text("<COLLADA><asset>")
    with pytest.raises(ValueError, match=r"bad.dae' is not a Collada \(XML\) file"):
        readable_mesh(str(tmp_path / "pkg" / "meshes" / "bad.dae"))


def test_the_kinova_preset_has_its_open_fingers_as_the_hand_and_points_them_down_at_home():
    robot = RobotModel.load(load_config(None, ROBOT_PRESETS["kinova"]).robot)
    assert robot.nq == 6 and robot.ee_mesh.is_watertight
    pts = robot.cloud.points
    # the open fingers lead along -z of link_6, 7 to 11 cm either side of the wrist's axis
    assert robot.tip_ee[2] < -0.15 and (pts[:, 1] > 0.07).sum() > 20 and (pts[:, 1] < -0.07).sum() > 20
    tip_home = se3.transform_points(robot.T_base_home, robot.tip_ee)
    np.testing.assert_allclose(tip_home, [0.35, 0.15, 0.45], atol=2e-3)
    np.testing.assert_allclose(se3.as_matrix(robot.T_base_home)[:3, 2], [0.0, 0.0, 1.0], atol=2e-3)
    assert robot.self_collision.violation(robot.q_neutral) is None


def test_an_end_effector_link_the_urdf_lacks_is_refused_with_its_links():
    # the UR5's URDF with the Panda's hand links (robot.urdf alone, without the preset's keys)
    with pytest.raises(ValueError, match=r"robot.ee_links: 'panda_hand' is not a link of .*ur5_gripper.urdf "
                                         r"\(links: .*'tool0'"):
        RobotModel.load(ur5_config(**{"robot.ee_links": ["panda_hand"]}).robot)


def test_an_end_effector_link_above_the_ee_frame_is_refused_and_one_left_out_below_is_warned(caplog):
    """The hand is what a wrist sensor at robot.ee_frame feels: a link above it cannot be part of
    it (the filter would explain touches the sensor never reports); a shaped link below it left
    out of robot.ee_links is felt but not modelled."""
    with pytest.raises(ValueError, match=r"robot.ee_links: 'wrist_3_link' does not hang from robot.ee_frame "
                                         r"'tool0'.*links from 'tool0' on: \['tool0'\]"):
        RobotModel.load(ur5_config(**{"robot.ee_frame": "tool0", "robot.ee_links": ["wrist_3_link", "tool0"]}).robot)
    with caplog.at_level("WARNING", logger="selfcal_core.robot"):
        robot = RobotModel.load(load_config(None, {"robot.ee_links": ["panda_hand", "panda_leftfinger"]}).robot)
    assert "leaves out 'panda_rightfinger'" in caplog.text and "panda_leftfinger" not in caplog.text
    assert robot.sensed_links == {"panda_hand", "panda_hand_tcp", "panda_leftfinger", "panda_rightfinger"}


@pytest.mark.slow
def test_the_ur5_converges_on_the_table_under_mujoco():
    """The whole loop with another arm: the UR5 and its gripper under MuJoCo (its contact
    physics, the wrist sensor's noise, the slow parts of every motion), M = 3000 on a 4 mm SDF,
    from a box of +-3 cm and 0.03 rad (seed 2's guess); no contact over the force limit."""
    cfg = ur5_config(**{"filter.particles": 3000, "sdf.resolution": 0.004, "max_actions": 20,
                        "initial_error_trans": 0.03, "initial_error_rot": 0.03})
    result = _calibrate_the_table(cfg, seed=2, driver="mujoco")
    assert result["converged"] and result["validation"]["passed"]
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02
    assert result["contacts_per_action"] > 3
    assert result["max_true_contact_force_n"] < cfg.contact.force_limit


@pytest.mark.slow
def test_the_xarm7_with_its_probe_converges_on_the_table_under_mujoco():
    """A second arm under MuJoCo, seven joints, its hand a tool mesh (the built-in probe): M =
    3000 on a 4 mm SDF, from a box of +-3 cm and 0.03 rad; no contact over the force limit."""
    cfg = load_config(None, {**ROBOT_PRESETS["xarm7"], "filter.particles": 3000, "sdf.resolution": 0.004,
                             "max_actions": 20, "initial_error_trans": 0.03, "initial_error_rot": 0.03})
    result = _calibrate_the_table(cfg, driver="mujoco")
    assert result["converged"] and result["validation"]["passed"]
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02
    assert result["contacts_per_action"] > 3
    assert result["max_true_contact_force_n"] < cfg.contact.force_limit


@pytest.mark.slow
def test_the_kinova_with_its_open_fingers_converges_on_the_table_under_exact_touches():
    """A third arm, its meshes Collada and its hand open fingers 21 cm apart: M = 3000 on a 4 mm
    SDF, from a box of +-3 cm and 0.03 rad."""
    cfg = load_config(None, {**ROBOT_PRESETS["kinova"], "filter.particles": 3000, "sdf.resolution": 0.004,
                             "max_actions": 20, "initial_error_trans": 0.03, "initial_error_rot": 0.03})
    result = _calibrate_the_table(cfg)
    assert result["converged"] and result["validation"]["passed"]
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02


@pytest.mark.slow
def test_the_panda_converges_in_the_workcell_under_exact_touches():
    """The built-in workcell (the table with a box and a post on it) as one environment: M = 3000
    on a 4 mm SDF, from a box of +-3 cm and 0.03 rad; some touches land on the box or the post."""
    cfg = load_config(None, {"filter.particles": 3000, "sdf.resolution": 0.004, "max_actions": 20,
                             "initial_error_trans": 0.03, "initial_error_rot": 0.03})
    touched = []
    result = _calibrate_the_table(cfg, source="workcell", touched=touched)
    assert result["converged"] and result["validation"]["passed"]
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02
    assert max(p[2] for p in touched) > 0.77  # above the table's top (0.75 m): on the box or the post


def probe_file(tmp_path):
    """A 12 cm rod of 8 mm radius with a 1 cm ball at its end, along +z from the origin."""
    rod = trimesh.creation.cylinder(radius=0.008, height=0.12, sections=24)
    rod.apply_translation([0.0, 0.0, 0.06])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.01)
    ball.apply_translation([0.0, 0.0, 0.12])
    path = tmp_path / "probe.stl"
    trimesh.boolean.union([rod, ball], engine="manifold").export(path)
    return str(path)


def probe_config(tmp_path, **overrides):
    """The Panda's hand without its fingers, the probe 5 cm out of it along the hand's z."""
    return load_config(None, {"robot.ee_links": ["panda_hand"], "robot.ee_mesh": probe_file(tmp_path),
                              "robot.ee_mesh_pose": [0.0, 0.0, 0.05, 0.0, 0.0, 0.0], **overrides})


def test_a_probe_from_a_mesh_file_joins_the_hand_and_leads_it(tmp_path):
    robot = RobotModel.load(probe_config(tmp_path).robot)
    np.testing.assert_allclose(robot.tip_ee, [0.0, 0.0, 0.18], atol=1e-3)  # the ball's far end
    assert robot.ee_mesh.is_watertight and robot.tool_mesh is not None
    on_probe = robot.cloud.points[:, 2] > 0.07  # beyond the hand's body
    assert on_probe.sum() >= 10 and np.all(np.hypot(*robot.cloud.points[on_probe, :2].T) <= 0.0101)
    bad = tmp_path / "open.stl"
    trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], [[0, 1, 2]]).export(bad)
    with pytest.raises(ValueError, match=r"robot.ee_mesh: mesh file .*open.stl"):
        RobotModel.load(probe_config(tmp_path, **{"robot.ee_mesh": str(bad)}).robot)
    with pytest.raises(ValueError, match=r"robot.ee_mesh: mesh file .*nope.stl' does not exist"):
        RobotModel.load(probe_config(tmp_path, **{"robot.ee_mesh": str(tmp_path / "nope.stl")}).robot)
    with pytest.raises(ConfigError, match=r"robot.ee_mesh_pose = \(0.0, 0.05\)"):
        RobotConfig(ee_mesh_pose=(0.0, 0.05))


@pytest.mark.slow
def test_a_probe_end_effector_converges_on_the_table_under_exact_touches(tmp_path):
    """The loop with a hand given as a mesh (the kinematic driver touches with the same surface):
    M = 3000 on a 4 mm SDF, from a box of +-3 cm and 0.03 rad."""
    cfg = probe_config(tmp_path, **{"filter.particles": 3000, "sdf.resolution": 0.004, "max_actions": 20,
                                    "initial_error_trans": 0.03, "initial_error_rot": 0.03})
    result = _calibrate_the_table(cfg)
    assert result["converged"] and result["validation"]["passed"]
    assert result["translation_error_m"] < 0.01 and result["rotation_error_rad"] < 0.02


@pytest.mark.parametrize("name", list(BUILTIN_OBJECTS))
def test_builtin_objects_are_closed_and_realistic(name):
    mesh = BUILTIN_OBJECTS[name].mesh()
    assert mesh.is_watertight and mesh.is_volume and mesh.volume > 0
    size = mesh.bounds[1] - mesh.bounds[0]
    assert np.all(size > 0.25) and np.all(size < 1.5), size
    assert abs(mesh.bounds[0][2]) < 1e-6  # stands on the floor
    # a union, not a concatenation: no face lies inside the solid
    centers = mesh.triangles_center - 1e-4 * mesh.face_normals
    outward = mesh.triangles_center + 1e-4 * mesh.face_normals
    assert mesh.contains(centers).mean() > 0.95 and not mesh.contains(outward).any()


def test_mesh_file_validation(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_mesh_file(str(tmp_path / "missing.stl"))
    bad = tmp_path / "garbage.stl"
    bad.write_bytes(b"\x00\x01 not a mesh")
    with pytest.raises(ValueError, match="garbage.stl"):
        load_mesh_file(str(bad))
    box = trimesh.creation.box(extents=(0.5, 0.4, 0.3))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])  # one face missing: repairable
    path = tmp_path / "open.stl"
    open_box.export(path)
    assert load_mesh_file(str(path)).is_watertight
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.2]], [[0, 1, 2], [1, 3, 2]])
    path = tmp_path / "sheet.ply"
    sheet.export(path)
    with pytest.raises(ValueError, match="sheet.ply.*not a closed surface"):
        load_mesh_file(str(path))


def test_environment_unions_several_objects(tmp_path):
    env = load_environment([("table", se3.IDENTITY), ("nightstand", se3.pose_from_xyz_rpy([0.9, 0, 0, 0, 0, 0]))])
    assert env.mesh.is_watertight
    assert env.mesh.bounds[1][0] > 1.0 and env.mesh.bounds[0][0] < -0.5


def test_config_file_errors(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text("[filter]\nparticles = 5000\nsigma_p = 0.004\n")
    cfg = load_config(str(p))
    assert cfg.filter.particles == 5000 and cfg.filter.sigma_p == 0.004
    p.write_text("[filter]\nparticle = 5000\n")
    with pytest.raises(ConfigError, match="filter.particle"):
        load_config(str(p))
    p.write_text("[convergence]\nbeta = 1.5\n")
    with pytest.raises(ConfigError, match="convergence.beta = 1.5"):
        load_config(str(p))
    p.write_text("[robot]\nself_clearance = -0.01\n")
    with pytest.raises(ConfigError, match=r"robot.self_clearance = -0.01.*0 to 0.1 m"):
        load_config(str(p))
    p.write_text("[filter\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(p))


@pytest.mark.parametrize("name", sorted(BUILTIN_OBJECTS))
def test_builtin_convex_parts_are_convex_and_make_up_the_object(name):
    """The parts the physics collides with: each convex, their union the estimator's mesh."""
    from selfcal_core.objects import manifold_to_trimesh, union

    obj = BUILTIN_OBJECTS[name]
    parts = obj.convex_parts()
    for p in parts:
        assert p.is_watertight and np.isclose(p.volume, p.convex_hull.volume, rtol=1e-6)
    mesh = obj.mesh()
    assert np.isclose(manifold_to_trimesh(union(obj.build())).volume, mesh.volume, rtol=1e-9)
    # every point of the parts' surfaces lies on or inside the object: none bulges out
    pts = np.concatenate([trimesh.sample.sample_surface(p, 300, seed=0)[0] for p in parts])
    assert trimesh.proximity.signed_distance(mesh, pts).min() > -1e-4


def test_placed_parts_follow_their_object_and_user_meshes_get_a_decomposition(tmp_path):
    from selfcal_core.config import SdfConfig
    from selfcal_core.environment import collision_parts

    T = se3.pose_from_xyz_rpy([0.9, 0.1, 0.0, 0.0, 0.0, 0.3])
    env = load_environment([("nightstand", T)])
    assert len(env.convex_parts) == len(BUILTIN_OBJECTS["nightstand"].convex_parts())
    lo = np.min([p.bounds[0] for p in env.convex_parts], axis=0)
    hi = np.max([p.bounds[1] for p in env.convex_parts], axis=0)
    np.testing.assert_allclose([lo, hi], env.mesh.bounds, atol=1e-9)
    # a user's L-shaped mesh: no exact parts, CoACD splits it into convex pieces near its surface
    at = trimesh.transformations.translation_matrix
    top = trimesh.creation.box(extents=(0.6, 0.4, 0.05), transform=at((0, 0, 0.7)))
    leg = trimesh.creation.box(extents=(0.05, 0.4, 0.7), transform=at((0.275, 0, 0.35)))
    path = tmp_path / "l.stl"
    trimesh.boolean.union([top, leg], engine="manifold").export(path)
    user = load_environment([(str(path), se3.IDENTITY)])
    assert user.convex_parts == ()
    parts = collision_parts(user, SdfConfig(cache_dir=str(tmp_path / "cache")))
    assert len(parts) >= 2 and all(p.is_convex for p in parts)
    pts = np.concatenate([trimesh.sample.sample_surface(p, 300, seed=0)[0] for p in parts])
    assert trimesh.proximity.signed_distance(user.mesh, pts).min() > -0.01
    again = collision_parts(user, SdfConfig(cache_dir=str(tmp_path / "cache")))  # from the cache
    assert len(again) == len(parts) and np.allclose(again[0].vertices, parts[0].vertices)
