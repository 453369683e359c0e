import numpy as np
import pytest

from selfcal_core import se3
from selfcal_core.actions import hand_quat
from selfcal_core.types import SlideCommand
from selfcal_core.config import RobotConfig, SimConfig
from selfcal_core.environment import load_environment
from selfcal_core.drivers.kinematic import KinematicTouchSimulator
from selfcal_core.objects import BUILTIN_OBJECTS
from selfcal_core.robot import RobotModel

TABLE_TOP = 0.75


@pytest.fixture(scope="module")
def setup():
    robot = RobotModel.load(RobotConfig())
    env = load_environment([("table", se3.IDENTITY)])
    T_true = BUILTIN_OBJECTS["table"].default_T_world_base
    return robot, env, T_true, KinematicTouchSimulator(robot, env, T_true, SimConfig(), seed=0)


def command(T_world_base, r_world, n_world, slide_world, max_slide=0.08, robot=None):
    T_base_world = se3.inverse(T_world_base)
    n = se3.quat_rotate(T_base_world[3:], n_world)
    d = se3.quat_rotate(T_base_world[3:], slide_world)
    return SlideCommand(1, se3.transform_points(T_base_world, r_world), n, d,
                        hand_quat(robot.config.approach_axis_ee, n, d, 0.0), 0.12, 0.2, max_slide, 0.01)


def tip_world(sim, robot, T_true, q):
    return se3.transform_points(se3.compose(T_true, robot.fk(q)), robot.tip_ee)


def test_touch_on_the_top_stops_at_the_true_surface(setup):
    robot, env, T_true, sim = setup
    # commanded with a 3 cm wrong belief of the height: the sim still stops on the real top
    T_belief = se3.compose(T_true, se3.pose_from_xyz_rpy([0, 0, 0.03, 0, 0, 0]))
    ev = sim.execute(command(T_belief, [-0.3, 0.0, TABLE_TOP], [0, 0, 1], [1, 0, 0], robot=robot))
    assert str(ev.outcome) == "touched" and ev.contact[0] == 1
    tip = tip_world(sim, robot, T_true, ev.q[0])
    assert abs(tip[2] - TABLE_TOP) < 1e-3  # the finger tips rest on the top, within 1 mm
    # the sim's exact gap agrees: in contact, not penetrating
    assert abs(sim.gap(robot.fk(ev.q[0]))) <= SimConfig().contact_tol + 1e-4


def test_slide_keeps_contact_then_reports_loss_at_the_edge(setup):
    robot, env, T_true, sim = setup
    # 5 cm from the side edge near the robot (y = -0.4), sliding towards it (-y) for up to 8 cm
    ev = sim.execute(command(T_true, [-0.3, -0.35, TABLE_TOP], [0, 0, 1], [0, -1, 0], robot=robot))
    assert ev.contact[0] == 1 and ev.contact[-1] == 0
    assert np.all(ev.contact[:-1] == 1)
    tips = np.stack([tip_world(sim, robot, T_true, q) for q in ev.q])
    np.testing.assert_allclose(tips[:-1, 2], TABLE_TOP, atol=1.5e-3)  # followed the top
    spacing = np.linalg.norm(np.diff(tips[:-1, :2], axis=0), axis=1)
    np.testing.assert_allclose(spacing, 0.01, atol=2e-3)  # one event per centimetre
    assert -0.45 < tips[-1, 1] < -0.38  # contact lost at the edge
    assert tips[-1, 2] < TABLE_TOP - 0.005  # the hand dropped over the edge


def test_approach_into_nothing_is_a_miss_with_free_events(setup):
    robot, env, T_true, sim = setup
    # a belief that puts the table 20 cm further to -y: the hand descends beside it
    ev = sim.execute(command(T_true, [-0.3, -0.6, TABLE_TOP], [0, 0, 1], [1, 0, 0], robot=robot))
    assert str(ev.outcome).startswith("missed")
    assert ev.count >= 1 and np.all(ev.contact == 0)


def test_encoder_noise_is_applied_to_reported_angles(setup):
    robot, env, T_true, _ = setup
    noisy = KinematicTouchSimulator(robot, env, T_true, SimConfig(encoder_noise=1e-3), seed=0)
    clean = KinematicTouchSimulator(robot, env, T_true, SimConfig(), seed=0)
    cmd = command(T_true, [-0.3, 0.0, TABLE_TOP], [0, 0, 1], [1, 0, 0], max_slide=0.03, robot=robot)
    a, b = noisy.execute(cmd), clean.execute(cmd)
    diff = a.q - b.q
    assert 2e-4 < np.std(diff) < 3e-3


def test_hitting_the_object_on_the_way_to_the_start_is_reported_as_a_contact(setup):
    robot, env, T_true, _ = setup
    sim = KinematicTouchSimulator(robot, env, T_true, SimConfig(), seed=0)
    # a belief of the top 15 cm too low puts the approach start (12 cm above it) inside the top
    ev = sim.execute(command(T_true, [-0.3, 0.0, TABLE_TOP - 0.15], [0, 0, 1], [1, 0, 0], robot=robot))
    assert str(ev.outcome) == "aborted: contact on the way to the start"
    assert list(ev.contact) == [1]
    assert -1.5e-3 <= sim.gap(robot.fk(ev.q[0])) <= SimConfig().contact_tol + 1e-4  # touching the true table


def test_a_non_finite_command_is_refused_with_no_events(setup):
    import dataclasses

    robot, env, T_true, sim = setup
    cmd = command(T_true, [-0.3, 0.0, TABLE_TOP], [0, 0, 1], [1, 0, 0], robot=robot)
    ev = sim.execute(dataclasses.replace(cmd, r_base=np.array([np.nan, 0.0, 0.0])))
    assert ev.count == 0 and str(ev.outcome).startswith("refused: bad command: SlideCommand.r_base")
