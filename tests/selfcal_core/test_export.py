"""export: every format read back by what reads it (pinocchio's URDF parser for the joint pasted
into the robot's own URDF, a YAML parser, the ROS 2 command's arguments, JSON) gives the pose
back within 1e-9."""

import json
import re
import shlex

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from selfcal_core import se3
from selfcal_core.export import Calibration, calibration_from_result, export
from selfcal_core.robot import fr3_urdf

poses = st.tuples(st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
                  st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))


def _calibration(p) -> Calibration:
    xyz, q = p
    cov = np.diag(np.arange(1.0, 7.0)) * 1e-6
    return Calibration(se3.pose(xyz, np.array(q) / np.linalg.norm(q)), "world", "base", cov)


def _same_pose(T_a: np.ndarray, T_b: np.ndarray) -> None:
    np.testing.assert_allclose(T_a[:3], T_b[:3], atol=1e-9)
    np.testing.assert_allclose(se3.as_matrix(T_a)[:3, :3], se3.as_matrix(T_b)[:3, :3], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(poses)
def test_urdf_joint_pasted_into_the_fr3_urdf_reads_back(p):
    import pinocchio as pin

    c = _calibration(p)
    urdf = open(fr3_urdf()).read()
    snippet = export(c, "urdf")
    robot_xml = re.sub(r"(<robot[^>]*>)", lambda m: m.group(1) + "\n" + snippet, urdf, count=1)
    model = pin.buildModelFromXML(robot_xml)
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    pin.updateFramePlacements(model, data)
    M = data.oMf[model.getFrameId("base")]
    _same_pose(se3.from_matrix(M.homogeneous), c.T_parent_child)
    assert "fixed-axis roll, pitch, yaw" in snippet


@settings(max_examples=25, deadline=None)
@given(poses)
def test_yaml_reads_back(p):
    c = _calibration(p)
    y = yaml.safe_load(export(c, "yaml"))
    t, q = y["translation"], y["rotation"]
    _same_pose(se3.pose([t["x"], t["y"], t["z"]], [q["x"], q["y"], q["z"], q["w"]]), c.T_parent_child)
    rpy = y["rpy"]
    _same_pose(se3.pose_from_xyz_rpy([t["x"], t["y"], t["z"], rpy["roll"], rpy["pitch"], rpy["yaw"]]),
               c.T_parent_child)
    assert (y["parent_frame"], y["child_frame"]) == ("world", "base")
    np.testing.assert_array_equal(np.array(y["covariance"]), c.covariance)


@settings(max_examples=25, deadline=None)
@given(poses)
def test_ros2_static_transform_arguments_read_back(p):
    c = _calibration(p)
    text = export(c, "ros2-tf")
    cmd = next(line for line in text.splitlines() if line.startswith("ros2 run tf2_ros"))
    words = shlex.split(cmd)[4:]
    a = dict(zip(words[::2], words[1::2]))
    _same_pose(se3.pose([float(a[f"--{k}"]) for k in "xyz"], [float(a[f"--q{k}"]) for k in "xyzw"]),
               c.T_parent_child)
    assert a["--frame-id"] == "world" and a["--child-frame-id"] == "base"
    launch = next(line for line in text.splitlines() if "arguments=" in line)
    assert eval(launch.split("arguments=", 1)[1].rstrip(")")) == words  # the launch snippet's list is the same


@settings(max_examples=25, deadline=None)
@given(poses)
def test_json_matrix_reads_back(p):
    c = _calibration(p)
    j = json.loads(export(c, "json"))
    _same_pose(se3.from_matrix(np.array(j["matrix"])), c.T_parent_child)
    _same_pose(se3.pose(j["xyz"], j["quat_xyzw"]), c.T_parent_child)


def test_bad_frames_and_formats_are_refused():
    T = se3.IDENTITY
    with pytest.raises(ValueError, match="child frame name 'my base'"):
        Calibration(T, "world", "my base")
    with pytest.raises(ValueError, match="unit quaternion"):
        Calibration(np.array([0, 0, 0, 0, 0, 0, 2.0]), "world", "base")
    with pytest.raises(ValueError, match="export format 'sdf'"):
        export(Calibration(T, "world", "base"), "sdf")
    with pytest.raises(ValueError, match="no estimate"):
        calibration_from_result({"converged": True}, "world", "base")
