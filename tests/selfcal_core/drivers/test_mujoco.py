"""The MuJoCo driver on the table at its default placement: touches, slides, edges, the force
limit and refusals, judged against the true geometry (table top at z = 0.75 m, its side edge at
y = -0.40 m, its front face at x = -0.60 m)."""

import dataclasses

import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.actions import hand_quat
from selfcal_core.types import OutcomeKind, SlideCommand
from selfcal_core.config import CalibrationConfig
from selfcal_core.environment import load_environment
from selfcal_core.drivers.mujoco import MujocoTouchDriver
from selfcal_core.objects import BUILTIN_OBJECTS
from selfcal_core.robot import RobotModel

T_TRUE = BUILTIN_OBJECTS["table"].default_T_world_base
CFG = CalibrationConfig()


@pytest.fixture(scope="module")
def robot():
    return RobotModel.load(CFG.robot)


@pytest.fixture(scope="module")
def env():
    return load_environment([("table", se3.IDENTITY)])


def make_driver(robot, env, **mujoco):
    return MujocoTouchDriver(robot, env, T_TRUE, dataclasses.replace(CFG.mujoco, **mujoco), CFG.contact, CFG.sdf,
                             seed=4)


@pytest.fixture(scope="module")
def driver(robot, env):
    return make_driver(robot, env)


def command(robot, r_world, n_world, slide_world, action=1, max_slide=0.08):
    T_base_world = se3.inverse(T_TRUE)
    r = se3.transform_points(T_base_world, np.asarray(r_world, dtype=float))
    n = se3.quat_rotate(T_base_world[3:], np.asarray(n_world, dtype=float))
    d = se3.quat_rotate(T_base_world[3:], np.asarray(slide_world, dtype=float))
    q = hand_quat(np.asarray(robot.config.approach_axis_ee), n, d, 0.0)
    return SlideCommand(action, r, n, d, q, 0.12, 0.2, max_slide, 0.01)


def tips_world(robot, q):
    return np.stack([se3.transform_points(T_TRUE, p + R @ robot.tip_ee)
                     for R, p in map(robot.fk_rotation_translation, q)])


def test_scene_collides_with_the_exact_parts_and_the_arm_rests_free(driver, env):
    m = driver.arm.model
    env_body = m.body("environment").id
    assert np.sum(m.geom_bodyid == env_body) == len(env.convex_parts) == 9
    assert driver.arm.data.ncon == 0  # at home: no self-contact, no contact with the table
    assert driver.detector.force < 1.0  # the hand's weight is compensated


@pytest.mark.parametrize("preset", ["panda", "ur5", "xarm7", "kinova"])
def test_the_hand_hits_its_own_arm_in_mujoco_where_the_planner_sees_it(preset, env):
    """RobotModel.self_collision is what MuJoCo collides: over 300 random postures, the hand's
    hulls penetrate an arm link's in the simulation exactly where the planner's model says so
    (the UR5's gripper reaches its forearm; coal's own hull of the forearm missed that by 17 cm;
    the xArm's hand is its last link and the probe on its flange)."""
    import mujoco

    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.drivers.mujoco import build_scene

    cfg = load_config(None, {} if preset == "panda" else ROBOT_PRESETS[preset])
    arm = RobotModel.load(cfg.robot)
    model, joints = build_scene(arm, env, se3.pose([0.0, 0.0, -5.0], [0, 0, 0, 1]), cfg.mujoco, cfg.sdf)  # far below
    data = mujoco.MjData(model)
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in joints]
    rng = np.random.default_rng(0)
    checked, disagree, hits = 0, [], []
    for _ in range(300):
        q = rng.uniform(arm.q_lower, arm.q_upper)
        data.qpos[qadr] = q
        mujoco.mj_forward(model, data)
        depth = min([c.dist for c in data.contact[:data.ncon]] + [1.0])  # (no object within 4 m)
        ours = arm.self_collision.distances(q).min()
        if min(abs(depth), abs(ours)) < 1e-4:
            continue  # grazing: either may call it
        checked += 1
        if (depth < 0) != (ours < 0):
            disagree.append((q, depth, ours))
        if depth < 0:
            hits.append(q)
    assert checked > 290 and len(hits) >= 5 and not disagree
    # a path from home through such a posture: flagged there, with the pair that hits
    index, (hand, link, gap) = arm.self_violation(np.stack([arm.q_neutral, hits[0]]))
    assert index == 1 and gap < 0 and (hand, link) in arm.self_collision.pairs
    assert hand in (*cfg.robot.ee_links, cfg.robot.ee_frame)


def test_the_kinova_hand_touches_the_object_with_convex_pieces_inside_its_hull(env, tmp_path):
    """MuJoCo collides a mesh as its hull, which stands up to 11 mm off the Kinova's hand: the
    object meets the hand's convex pieces instead (placed where the hand is, also where its
    collision mesh has an origin of its own: inside its hull, as wide), the arm still its hull
    (RobotModel.self_collision's)."""
    import re

    import mujoco

    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.drivers.mujoco import build_scene
    from selfcal_core.robot import resolve_urdf, urdf_text

    cfg = load_config(None, ROBOT_PRESETS["kinova"])
    text = urdf_text(*resolve_urdf(cfg.robot))  # mesh paths absolute: it loads from anywhere
    origin = '<origin xyz="0.01 -0.02 0.03" rpy="0.3 -0.2 0.1"/>'
    text, n = re.subn(r'(<link name="j2s6s200_link_6">.*?<collision>)', r"\1" + origin, text, count=1, flags=re.S)
    assert n == 1
    (tmp_path / "kinova.urdf").write_text(text)
    cfg = load_config(None, {**ROBOT_PRESETS["kinova"], "robot.urdf": str(tmp_path / "kinova.urdf")})
    arm = RobotModel.load(cfg.robot)
    model, _ = build_scene(arm, env, se3.pose([0.0, 0.0, -5.0], [0, 0, 0, 1]), cfg.mujoco, cfg.sdf)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def world_vertices(g):
        m = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        return v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]

    hand = model.body("j2s6s200_link_6").id
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == hand]
    env_bit, arm_bit = 1, 2
    (hull,) = [g for g in geoms if not model.geom_conaffinity[g] & env_bit]  # the arm's to meet
    pieces = [g for g in geoms if model.geom_conaffinity[g] == env_bit]  # the object's
    assert model.geom_conaffinity[hull] == arm_bit and len(pieces) >= 10
    outer = trimesh.Trimesh(world_vertices(hull)).convex_hull
    inner = np.concatenate([world_vertices(g) for g in pieces])
    assert trimesh.proximity.signed_distance(outer, inner).min() >= -1e-4  # none outside the hull
    assert np.allclose(inner.min(axis=0), outer.bounds[0], atol=1e-3)
    assert np.allclose(inner.max(axis=0), outer.bounds[1], atol=1e-3)


def test_a_transit_that_turns_back_comes_to_rest_there_and_reads_no_touch(env):
    """The way from an action's start home and out again turns back at home: tracked through
    that corner at transit speed, the Kinova's wrist reversing read 7.7 N at its sensor (a touch
    on the way, at 8 N, 45 cm from the table). The arm comes to rest at corners."""
    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.actions import path_corners

    path = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.5, 1.5], [1.0, 0.0]])
    assert path_corners(path) == [3, 5]  # a right angle (the repeated point skipped), a reversal; not 45 degrees

    cfg = load_config(None, ROBOT_PRESETS["kinova"])
    arm = RobotModel.load(cfg.robot)
    driver = MujocoTouchDriver(arm, env, se3.pose([0.0, 0.0, -5.0], [0, 0, 0, 1]), cfg.mujoco, cfg.contact, cfg.sdf,
                               seed=1)
    away = np.array([1.418, 1.792, 3.662, 0.15, 2.529, 4.475])  # an action's start (seed 1's fifth)
    out = np.linspace(arm.q_neutral, away, 40)
    driver._move_joints(out, cfg.mujoco.transit_speed, "transit", False)
    driver._hold(0.5, "tare")
    forces = []
    advance = driver._advance

    def measured(state, phase):
        touching = advance(state, phase)
        forces.append(driver.detector.force)
        return touching

    driver._advance = measured
    assert driver._move_joints(np.concatenate([out[::-1], out[1:]]), cfg.mujoco.transit_speed, "transit", True) is None
    assert max(forces) < 0.25 * cfg.contact.transit_threshold
    assert np.allclose(driver.arm.q(), away, atol=2e-3)


def test_the_planners_travel_time_is_the_transits_robot_time(robot, env):
    """What the planner reckons a transit takes (actions.travel_time: its fastest point's travel
    at each speed, split where the hand has `slow` m to go, the ramps) is what the driver takes,
    to the settling at each end: the planner refuses actions that would outlast
    mujoco.max_action_time by it (timed by the hand's travel, it took the Kinova's 2.2 m slow
    transits for 73 s; they were aborted at 120 s)."""
    from selfcal_core.actions import command_route, travel_time

    driver, slow = make_driver(robot, env, park_timeout=0.0), 1.0  # m: the way's last metre at near speed
    cmd = dataclasses.replace(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0]), slow_distance=slow)
    driver.execute(cmd)
    took = driver.stats()["robot_time_by_phase_s"]["transit"]
    reckoned = travel_time(robot, command_route(robot, cmd), slow, CFG.mujoco.transit_speed, CFG.mujoco.near_speed)
    assert reckoned <= took < reckoned + 2.0


def test_a_link_driven_into_the_table_meets_it_no_faster_than_the_speed_asked(env):
    """A joint path is timed by the fastest point of the whole arm, and its speed is a bound:
    timed by the finger tips' average speed, the UR5's wrist_2_link, swung down into the table
    top by the shoulder with the hand turned up, moved at up to 0.22 m/s where 0.1 m/s was asked
    and met the table at 39.4 N true (the arm's reflex fires at 20 N: a link's impact is over
    before it acts)."""
    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.drivers.skill import _Abort

    cfg = load_config(None, ROBOT_PRESETS["ur5"])
    arm = RobotModel.load(cfg.robot)
    # the base in front of the table's front face, its top 30 cm above the base
    driver = MujocoTouchDriver(arm, env, se3.pose([-0.7, 0.0, 0.45], [0, 0, 0, 1]), cfg.mujoco, cfg.contact,
                               cfg.sdf, seed=1)
    hand_up = arm.q_neutral + np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    driver._move_joints(np.linspace(arm.q_neutral, hand_up, 20), cfg.mujoco.transit_speed, "transit", False)
    driver._hold(0.5, "tare")
    driver.arm.begin_action()
    qs, advance = [], driver._advance

    def recorded(state, phase):
        qs.append(state.q.copy())
        return advance(state, phase)

    driver._advance = recorded
    speed = 0.1
    with pytest.raises(_Abort, match="arm collision .* wrist_2_link"):
        driver._move_joints(np.linspace(hand_up, hand_up + np.array([0.0, 0.7, 0, 0, 0, 0]), 60), speed, "transit",
                            True)
    pts = np.stack([arm.body_points_base(q) for q in qs[::5]])  # (encoder noise averages out over 5 ms)
    fastest = np.linalg.norm(np.diff(pts, axis=0), axis=2).max(axis=1) / (5 * driver.arm.timestep)
    assert fastest.max() < 1.2 * speed  # (the joint impedance lags the ramp up, then overshoots it by 13%)
    assert driver.arm.action_true_force_n < cfg.contact.force_limit


def test_a_slide_slowed_where_the_estimate_is_unsure_meets_the_unplanned_gently():
    """Planned on the workcell's table top 3 cm in front of its box, under an estimate off by
    what an early one may be, the UR5's gripper lands on the box's top edge instead and slides
    across it. At slide speed (2 cm/s) the contact chatters, up to 23.1 N true (the wrist reads
    5.5 N); with the slide's slow stretch at slide_near_speed (1 cm/s), 11.8 N."""
    from selfcal_core.config import ROBOT_PRESETS, load_config
    from selfcal_core.scene import load_scene

    cfg = load_config(None, ROBOT_PRESETS["ur5"])
    arm = RobotModel.load(cfg.robot)
    scene = load_scene("workcell")
    T_world_base = scene.T_world_base_default
    yaw = 0.3  # the box's: 20 cm along x, its centre at (-0.35, 0) on the 0.75 m table top
    along = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    T_base_world = se3.inverse(T_world_base)
    r = se3.transform_points(T_base_world, np.array([-0.35, 0.0, 0.75]) - 0.13 * along)
    n, d = (se3.quat_rotate(T_base_world[3:], v) for v in (np.array([0.0, 0, 1]), along))
    cmd = SlideCommand(1, r, n, d, hand_quat(np.asarray(arm.config.approach_axis_ee), n, d, 0.0), 0.12, 0.2, 0.08,
                       0.01)
    peaks, slide_time = [], []
    for slow in (0.0, cmd.max_slide):
        driver = MujocoTouchDriver(arm, scene.env, T_world_base, cfg.mujoco, cfg.contact, cfg.sdf, seed=3)
        ev = driver.execute(dataclasses.replace(cmd, slow_slide=slow))
        assert str(ev.outcome) == "touched" and ev.count >= 5, (slow, ev.outcome, ev.count)
        peaks.append(driver.stats()["max_true_contact_force_n"])
        slide_time.append(driver.stats()["robot_time_by_phase_s"]["slide"])
    assert peaks[1] < 15.0 and peaks[1] < peaks[0], peaks
    assert slide_time[1] > 1.5 * slide_time[0], slide_time


@pytest.mark.parametrize("preset, hand, above", [
    ("panda", {"panda_hand", "panda_leftfinger", "panda_rightfinger"}, "panda_link7"),
    ("ur5", {"wrist_3_link", "ee_link", "tool0"}, "wrist_2_link"),  # the gripper's boxes and the wrist's last link
    ("xarm7", {"link_eef"}, "link7"),  # the probe
    ("kinova", {"j2s6s200_link_6", "j2s6s200_link_finger_1", "j2s6s200_link_finger_tip_1",
                "j2s6s200_link_finger_2", "j2s6s200_link_finger_tip_2"}, "j2s6s200_link_5"),  # its meshes Collada
])
def test_the_hand_is_what_the_wrist_sensor_feels(preset, hand, above, env):
    """Contacts count as the hand's (not the arm reflex's) only on the ee body and what hangs
    from it: the F/T sensor there does not feel a link above it, on a real arm or in MuJoCo."""
    from selfcal_core.config import ROBOT_PRESETS, load_config

    cfg = load_config(None, {} if preset == "panda" else ROBOT_PRESETS[preset])
    arm = MujocoTouchDriver(RobotModel.load(cfg.robot), env, T_TRUE, cfg.mujoco, cfg.contact, cfg.sdf).arm
    m = arm.model
    bodies = {m.body(int(m.geom_bodyid[g])).name for g in arm._hand_geoms}
    assert bodies == hand
    assert any(m.body(int(b)).name == above for b in m.geom_bodyid)  # a link with geometry, not the hand's


def test_joint_damping_is_linear_as_the_link_side_torques_assume(driver):
    """The sensors' link-side torques subtract joint_damping * dq; MuJoCo >= 4.1 takes a joint's
    damping as polynomial coefficients, and [d, d, d] made d (dq + dq^2 + dq^3): 2.7 N of phantom
    force at the hand at 0.85 rad/s for the joint-torque contact source."""
    import mujoco

    m = driver.arm.model
    d = mujoco.MjData(m)
    dofs = driver.arm._dadr
    d.qpos[driver.arm._qadr] = driver.robot.q_neutral
    d.qvel[dofs] = np.linspace(-1.5, 1.5, driver.robot.nq)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_passive[dofs], -CFG.mujoco.joint_damping * d.qvel[dofs], atol=1e-9)


def test_single_touch_finds_the_table_top(driver, robot):
    ev = driver.execute(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0], max_slide=0.03))
    assert str(ev.outcome) == "touched"
    assert ev.contact[0] == 1
    tip = tips_world(robot, ev.q[:1])[0]
    assert abs(tip[2] - 0.75) < 0.003, tip
    assert np.linalg.norm(tip[:2] - [-0.45, 0.0]) < 0.005
    assert driver.arm.action_true_force_n < CFG.contact.force_limit


def test_slide_keeps_contact_on_the_face_and_reports_the_edge(driver, robot):
    # the edge 7 cm away; 10 cm of slide target, since the hand lags its target by about 1 cm
    ev = driver.execute(command(robot, [-0.45, -0.33, 0.75], [0, 0, 1], [0, -1, 0], action=2, max_slide=0.1))
    tips = tips_world(robot, ev.q)
    assert str(ev.outcome) == "touched"
    assert ev.contact[:-1].all() and ev.contact[-1] == 0, ev.contact
    assert len(ev.contact) >= 7  # the touch, then one per cm up to the edge 7 cm away
    assert np.all(np.abs(tips[:-1, 2] - 0.75) < 0.003)
    assert np.all(np.abs(np.diff(tips[:-1, 1]) + 0.01) < 0.002)  # 1 cm apart along the slide
    assert -0.43 < tips[-1, 1] < -0.395  # contact lost just past the edge


def test_force_limit_aborts_an_action_commanded_into_a_wall(robot, env):
    fast = make_driver(robot, env, approach_speed=0.3)
    ev = fast.execute(command(robot, [-0.6, 0.0, 0.73], [-1, 0, 0], [0, 1, 0]))
    assert str(ev.outcome).startswith("aborted: force limit"), str(ev.outcome)
    assert ev.contact.tolist()[-1] == 1  # the hit itself is observed
    assert abs(tips_world(robot, ev.q[-1:])[0][0] + 0.6) < 0.005
    # the arm backed off and went home: the next, gentle action works
    ok = fast.execute(dataclasses.replace(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0], 2,
                                                  max_slide=0.02)))
    assert fast.stats()["max_contact_force_n"] > CFG.contact.force_limit
    assert ok.contact[0] == 1 or str(ok.outcome) == "touched"


def test_an_approach_that_brings_a_joint_to_its_limit_ends_there(robot, env):
    """A joint on its stop takes a torque the joint-torque source reads as a touch: the approach
    is aborted before. Here the stop band is widened to just past the start posture's closest
    joint, so the approach ends at once, with no event, and the arm goes home."""
    from selfcal_core.actions import ee_pose_for_tip, transit_joint_path, transit_waypoints

    cmd = command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0], max_slide=0.03)
    T_start = ee_pose_for_tip(cmd.r_base + cmd.standoff * cmd.n_base, cmd.quat_base_ee, robot.tip_ee)
    q_start = transit_joint_path(robot, transit_waypoints(robot.T_base_home, T_start, cmd.n_base, None), None)[-1]
    gap = np.minimum(q_start - robot.q_lower, robot.q_upper - q_start)
    assert gap.min() > 0.05  # planned inside the IK's margin
    drv = make_driver(robot, env, joint_limit_stop=float(gap.min()) + 0.01)
    ev = drv.execute(cmd)
    assert "at its limit" in str(ev.outcome) and str(ev.outcome).startswith("aborted"), str(ev.outcome)
    assert ev.count == 0
    assert np.max(np.abs(drv.arm.q() - robot.q_neutral)) < 0.02


def test_unreachable_commands_are_refused_before_moving(driver, robot):
    t0 = driver.robot_time_s
    ev = driver.execute(command(robot, [1.5, 0.0, 0.75], [0, 0, 1], [1, 0, 0], action=3))
    assert str(ev.outcome).startswith("refused"), str(ev.outcome)
    assert ev.count == 0 and driver.robot_time_s == t0


def test_stats_report_simulated_time_and_forces(robot, env):
    drv = make_driver(robot, env)
    drv.execute(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0], max_slide=0.03))
    s = drv.stats()
    assert s["sim_time_s"] > 5.0
    assert 0.0 < s["max_contact_force_n"] < CFG.contact.force_limit
    assert s["max_true_contact_force_n"] > 0.0
    # every control period counted once, in the phase it was spent in; a touch and its slide
    # move the arm through each
    by_phase = s["robot_time_by_phase_s"]
    assert sum(by_phase.values()) == pytest.approx(s["sim_time_s"], abs=1e-6)
    assert all(by_phase[p] > 0.0 for p in ("tare", "transit", "approach", "slide", "retract")), by_phase


def test_a_stop_request_cuts_the_action_short_and_the_arm_goes_home(robot, env):
    calls = {"n": 0}

    def should_stop():  # the service's SIGTERM arrives 2 s (simulated) into the action
        calls["n"] += 1
        return calls["n"] > 2000

    drv = MujocoTouchDriver(robot, env, T_TRUE, CFG.mujoco, CFG.contact, CFG.sdf, seed=4, should_stop=should_stop)
    ev = drv.execute(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0]))
    assert str(ev.outcome).startswith("aborted: stopped: the driver is shutting down"), str(ev.outcome)
    assert ev.count == 0  # it was still on its way to the start
    assert np.max(np.abs(drv.arm.q() - robot.q_neutral)) < 0.01  # back home
    assert drv.last.robot_time_s < 10.0


def test_a_non_finite_command_is_refused_before_the_arm_moves(driver, robot):
    """NaN in the slide direction once made MuJoCo unstable with an 89 N true peak."""
    t0, q0 = driver.robot_time_s, driver.arm.q().copy()
    bad = dataclasses.replace(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [-1, 0, 0], action=9),
                              slide_base=np.array([np.nan, 0.0, 0.0]))
    ev = driver.execute(bad)
    assert ev.outcome.kind is OutcomeKind.REFUSED and "slide_base" in ev.outcome.reason and ev.count == 0
    assert driver.robot_time_s == t0 and np.array_equal(driver.arm.q(), q0)
    assert driver.arm.action_true_force_n == 0.0


def test_after_a_slide_the_hand_goes_back_along_it_before_it_lifts(robot, env):
    """The way a slide came is free; straight up from where it ended may not be (a hand slid under
    a table's top pressed up into it, 30.8 N true): the retract goes back along the slide just
    above the touch height, and rises only above the touch point, slowly while it is near."""
    seen, drv = [], None

    def on_sample(_, phase):
        if drv is not None:  # (the driver settles its arm before it exists)
            seen.append((phase, drv.arm.tip()[0].copy()))

    drv = MujocoTouchDriver(robot, env, T_TRUE, CFG.mujoco, CFG.contact, CFG.sdf, seed=4, on_sample=on_sample)
    ev = drv.execute(command(robot, [-0.45, 0.0, 0.75], [0, 0, 1], [0, -1, 0], max_slide=0.06))
    assert str(ev.outcome) == "touched" and ev.contact.all(), (str(ev.outcome), ev.contact)
    touch = tips_world(robot, ev.q[:1])[0]
    back = np.array([p for phase, p in seen if phase == "retract"])
    slid = np.array([p for phase, p in seen if phase == "slide"])
    assert np.linalg.norm(slid[-1, :2] - touch[:2]) > 0.04  # the slide went somewhere
    high = np.nonzero(back[:, 2] > touch[2] + 0.02)[0][0]  # the first sample 2 cm over the surface
    assert np.linalg.norm(back[high, :2] - touch[:2]) < 0.01, (back[high], touch)
    assert back[:high, 2].max() < touch[2] + 0.02 and back[:high, 2].min() > touch[2] - 0.005
    assert drv.arm.action_true_force_n < CFG.contact.force_limit
    # then up the approach's line, whose lead was free: at near_speed to 5 cm over the surface
    # (the hand's other parts may meet what overhangs the face), then faster, at most at transit
    # speed
    assert back[:, 2].max() > touch[2] + 0.08, back[:, 2].max() - touch[2]
    up = np.nonzero(back[:, 2] > touch[2] + 0.08)[0][0]
    dt, mj = CFG.mujoco.timestep, CFG.mujoco
    rise = np.diff(back[high:up + 1, 2]) / dt  # m/s upwards, from 2 cm over the surface
    over = back[high + 1:up + 1, 2] - touch[2]
    assert rise[over < 0.045].max() < 1.15 * mj.near_speed, rise[over < 0.045].max()
    assert rise[over > 0.06].max() > 2.0 * mj.near_speed, rise[over > 0.06].max()
    speed = np.linalg.norm(np.diff(back[high:up + 1], axis=0), axis=1) / dt
    assert speed.max() < 1.15 * mj.transit_speed, speed.max()


def test_a_slide_holds_the_measured_press_when_the_arm_presses_short(env):
    """A Franka's impedance presses through a spring whose target is off by the kinematic models'
    disagreement: here the arm's feed-forward falls 3 N short (4 N commanded, 1 N pressed, under
    the 1.5 N off threshold). The press follows the measured force back up and the slide keeps
    its contact to the edge."""
    robot = RobotModel.load(CFG.robot)  # its own: the IK's restarts draw from the model's generator
    drv = make_driver(robot, env)
    track = drv.arm.track_cartesian

    def short(p_tip, R_tip, q_posture, force):
        return track(p_tip, R_tip, q_posture, None if force is None else force + np.array([0.0, 0.0, 3.0]))

    drv.arm.track_cartesian = short
    ev = drv.execute(command(robot, [-0.45, -0.33, 0.75], [0, 0, 1], [0, -1, 0], max_slide=0.1))
    assert str(ev.outcome) == "touched", str(ev.outcome)
    tips = tips_world(robot, ev.q)
    assert ev.contact[:-1].all() and ev.contact[-1] == 0 and len(ev.contact) >= 7, ev.contact
    assert -0.43 < tips[-1, 1] < -0.395  # contact lost at the edge, not where the slide began
    assert drv.arm.action_true_force_n < CFG.contact.force_limit


def test_the_arm_waits_at_the_start_and_hops_from_there_to_the_next_one(robot, env):
    """After a touch the arm waits at the action's start. A next command that hops from there
    goes straight on, never near home, in less robot time than a command that does not: that
    one goes home first, the way the arm came, then out. go_home brings a waiting arm home."""
    from selfcal_core.actions import command_route, command_start, hop_joint_path, hop_via, travel_time
    from selfcal_core.types import TRANSIT_BACKOFF

    seen, drv = [], None

    def on_sample(_, phase):
        if drv is not None:
            seen.append((drv.detector.action, phase, drv.arm.q().copy()))

    drv = MujocoTouchDriver(robot, env, T_TRUE, CFG.mujoco, CFG.contact, CFG.sdf, seed=4, on_sample=on_sample)
    a, b, c = (command(robot, r, [0, 0, 1], [-1, 0, 0], action=k + 1, max_slide=0.03)
               for k, r in enumerate(([-0.45, 0.0, 0.75], [-0.40, 0.1, 0.75], [-0.45, -0.1, 0.75])))
    assert str(drv.execute(a).outcome) == "touched"
    start_a, start_b = command_start(a, robot.tip_ee), command_start(b, robot.tip_ee)
    assert np.linalg.norm(robot.fk(drv.arm.q())[:3] - start_a[:3]) < 0.02  # it waits there (as it tracked it)
    via = hop_via(start_a, a.n_base, start_b, b.n_base)
    hop = hop_joint_path(robot, drv.arm.q(), via, start_b, command_route(robot, b)[-1])
    assert hop is not None
    time_in = {}
    for cmd in (dataclasses.replace(b, hop_from=1, hop_via_base=via, hop_slow_distance=0.02), c):
        t0 = drv.phase_time_s["transit"]
        assert str(drv.execute(cmd).outcome) == "touched"
        time_in[cmd.action] = drv.phase_time_s["transit"] - t0
    from_home = lambda k: min(np.max(np.abs(q - robot.q_neutral))  # noqa: E731
                              for action, phase, q in seen if action == k and phase == "transit")
    # (through home without stopping there: the arm lags its target by ~0.2 rad at speed)
    assert from_home(2) > 1.0 and from_home(3) < 0.3, (from_home(2), from_home(3))
    assert time_in[2] < time_in[3] - 2.0, time_in
    # what the planner reckons the hop takes, its slow way out of the start with it (actions.travel_time)
    reckoned = travel_time(robot, hop, 0.02, CFG.mujoco.transit_speed, CFG.mujoco.near_speed, TRANSIT_BACKOFF)
    assert reckoned <= time_in[2] < reckoned + 2.0, (reckoned, time_in[2])

    def leaving_speed(k):  # m/s: the hand's fastest over its first 9 cm from the start it waited at
        p = np.array([robot.fk(q)[:3] for action, phase, q in seen if action == k and phase == "transit"])
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        return float(step[np.cumsum(step) < 0.09].max() / drv.arm.timestep)

    # it begins next to the object (from under a table's top, at transit speed the arm rose into it)
    assert max(leaving_speed(2), leaving_speed(3)) < 1.2 * CFG.mujoco.near_speed
    drv.go_home()
    assert np.max(np.abs(drv.arm.q() - robot.q_neutral)) < 0.02
    assert drv.arm.max_true_force_n < CFG.contact.force_limit


def test_each_sensor_reads_its_own_noise_about_its_offset_at_rest(robot, env):
    """Held still, the wrench, the encoders and the joint torques scatter by their own configured
    noise about a constant offset (the noise is drawn a block of samples at a time)."""
    drv = make_driver(robot, env, wrench_noise_force=0.5, wrench_noise_torque=0.05, encoder_noise=2e-4,
                      torque_noise=0.2)
    q = drv.arm.q()
    for _ in range(500):  # settle
        drv.arm.track_joints(q)
    samples = [drv.arm.track_joints(q) for _ in range(2500)]  # across the 1000-sample blocks
    wrench = np.stack([s.wrench_ee for s in samples])
    enc = np.stack([s.q for s in samples]) - drv.arm.q()[None]  # (the arm stands still to < 1e-7 rad)
    tau = np.stack([s.tau for s in samples])
    for got, want in ((wrench[:, :3], 0.5), (wrench[:, 3:], 0.05), (enc, 2e-4), (tau, 0.2)):
        np.testing.assert_allclose(got.std(axis=0), want, rtol=0.1)
    # white: successive samples are uncorrelated, also across a block's end
    x = wrench[:, 0] - wrench[:, 0].mean()
    assert abs(x[1:] @ x[:-1]) / (x @ x) < 0.1


def test_the_impedance_law_is_the_explicit_nullspace_projection():
    """TorqueImpedance.cartesian against its formula in float64 with the projector formed:
    tau = J^T F + (I - J^T (J J^T + eps)^-1 J) (kn (q_p - q) - 2 sqrt(kn) dq) + bias."""
    from selfcal_core.drivers.skill import TorqueImpedance

    rng = np.random.default_rng(0)
    cfg = CFG.mujoco
    for nq in (6, 7):
        law = TorqueImpedance(dataclasses.replace(cfg, joint_stiffness=(100.0,) * nq), nq)
        J, q, dq, qp, bias = rng.normal(size=(6, nq)), rng.normal(size=nq), rng.normal(size=nq), \
            rng.normal(size=nq), rng.normal(size=nq)
        p, p_tip, force = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        R, R_tip = (se3.as_matrix(se3.pose_from_xyz_rpy(np.r_[0, 0, 0, rng.normal(size=3)]))[:3, :3] for _ in range(2))
        tau = law.cartesian(J, q, dq, p, R, p_tip, R_tip, qp, force, bias)
        K = np.array([cfg.stiffness_trans] * 3 + [cfg.stiffness_rot] * 3)
        D = 2.0 * cfg.damping_ratio * np.sqrt(K * np.array([2.0] * 3 + [0.05] * 3))
        e_rot = 0.5 * sum(np.cross(R[:, i], R_tip[:, i]) for i in range(3))
        F = K * np.r_[p_tip - p, e_rot] - D * (J @ dq) + np.r_[force, 0, 0, 0]
        kn = cfg.nullspace_stiffness
        null = np.eye(nq) - J.T @ np.linalg.inv(J @ J.T + 1e-4 * np.eye(6)) @ J
        want = J.T @ F + null @ (kn * (qp - q) - 2.0 * np.sqrt(kn) * dq) + bias
        np.testing.assert_allclose(tau, want, rtol=1e-9, atol=1e-9)


def test_the_way_back_to_a_start_at_the_face_stops_where_it_meets_something(robot):
    """A shelf's side touched at once from a start the estimate put 6 cm off it (action 2 of a
    MuJoCo shelf run, seed 3): the slide pushes into a board after a centimetre, and the way back
    down the approach's line to that start met something 2.5 cm short of it and pressed the hand
    in at 38 N true, then waited there pressing. It stops where the force grows and goes home from
    there, up the way it came in, under the force limit."""
    shelf = BUILTIN_OBJECTS["shelf"].default_T_world_base
    assert np.allclose(shelf, [-0.62, 0.0, 0.55, 0, 0, 0, 1])
    drv = MujocoTouchDriver(robot, load_environment([("shelf", se3.IDENTITY)]), shelf, CFG.mujoco, CFG.contact,
                            CFG.sdf, seed=3)
    cmd = SlideCommand(2, np.array([0.43257, -0.31407, 0.37242]), np.array([-0.00537, -0.99971, 0.02358]),
                       np.array([0.91745, -0.01431, -0.39759]), np.array([0.14717, 0.70009, 0.68454, -0.14006]),
                       0.06, 0.2, 0.08, 0.01, q_start=np.array([1.50357, -1.45413, -1.62265, -1.077, 0.10559,
                                                                 1.01267, -1.9503]),
                       slow_distance=0.88724, via_base=np.array([[0.42996, -0.58687, 0.37934, 0.14717, 0.70009,
                                                                  0.68454, -0.14006]]), slow_slide=0.08)
    cmd = dataclasses.replace(cmd, n_base=cmd.n_base / np.linalg.norm(cmd.n_base),
                              slide_base=cmd.slide_base / np.linalg.norm(cmd.slide_base),
                              quat_base_ee=cmd.quat_base_ee / np.linalg.norm(cmd.quat_base_ee))
    ev = drv.execute(cmd)
    assert str(ev.outcome) == "touched" and ev.contact[0] == 1, str(ev.outcome)
    assert drv.arm.action_true_force_n < CFG.contact.force_limit, drv.arm.action_true_force_n
    assert np.max(np.abs(drv.arm.q() - robot.q_neutral)) < 0.02  # home, not waiting at that start
