"""What a 3D panel draws (services/wire/scene.py): meshes that load back to the geometry they came
from, link frames where the kinematics put them, the planned touch where the command says, contact
residuals the filter's distances give; and a recording whose Foxglove topics decode with the
schemas embedded in it, their frames joined up from `world` to every link."""

import io

import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from services.wire import codec, scene, topics
from services.wire.proto import selfcal_v1_pb2 as pb


@pytest.fixture(scope="module")
def robot():
    from selfcal_core.config import CalibrationConfig
    from selfcal_core.robot import RobotModel

    return RobotModel.load(CalibrationConfig().robot)


def _glb(model) -> trimesh.Trimesh:
    return trimesh.load(io.BytesIO(model.data), file_type="glb", force="mesh")


def test_the_scene_carries_the_environment_and_every_link_as_meshes_in_their_frames(robot):
    from selfcal_core.environment import load_environment

    env = load_environment([("table", se3.IDENTITY)])
    msg = scene.run_scene(env, robot, 5.0)
    ents = {e.id: e for e in msg.entities}
    assert set(ents) == {"environment"} | {f"arm/{name}" for _, name, _ in robot.link_meshes}
    assert ents["environment"].frame_id == "world" and not ents["environment"].frame_locked
    back = _glb(ents["environment"].models[0])
    assert len(back.faces) == len(env.mesh.faces)
    assert np.allclose(back.bounds, env.mesh.bounds, atol=1e-6)
    for _, name, mesh in robot.link_meshes:
        e = ents[f"arm/{name}"]
        assert e.frame_id == name and e.frame_locked and e.models[0].media_type == "model/gltf-binary"
        assert np.allclose(_glb(e.models[0]).bounds, mesh.bounds, atol=1e-6)
    # the hand is the filter's end-effector surface, in the ee frame
    assert robot.link_meshes[-1][1] == robot.config.ee_frame and robot.link_meshes[-1][2] is robot.ee_mesh


def test_link_frames_put_the_hand_where_the_kinematics_do(robot):
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.q_lower, robot.q_upper)
    msg = scene.link_transforms(robot, q, 1.5)
    assert [t.parent_frame_id for t in msg.transforms] == [scene.BASE_FRAME] * len(robot.link_meshes)
    hand = msg.transforms[-1]
    T = np.array([hand.translation.x, hand.translation.y, hand.translation.z,
                  hand.rotation.x, hand.rotation.y, hand.rotation.z, hand.rotation.w])
    assert hand.child_frame_id == robot.config.ee_frame
    assert np.abs(T[:3] - robot.fk(q)[:3]).max() < 1e-5 and se3.geodesic_angle(T[3:], robot.fk(q)[3:]) < 3e-5
    # the link meshes at those frames lie where the arm's own surface samples are
    poses = robot.link_poses(q)
    verts = np.concatenate([se3.transform_points(T, m.vertices) for (_, _, m), T in zip(robot.link_meshes, poses)])
    pts = robot.arm_points_base(q)
    assert np.all(pts.min(axis=0) > verts.min(axis=0) - 1e-3) and np.all(pts.max(axis=0) < verts.max(axis=0) + 1e-3)


def test_the_plan_is_an_arrow_onto_the_reference_contact_and_the_slide_from_it():
    T = se3.pose_from_xyz_rpy([0.4, -0.2, 0.1, 0.1, -0.2, 0.7])
    cmd = pb.SlideCommand(r_base=[0.5, 0.1, 0.2], n_base=[0, 0, 1], slide_base=[1, 0, 0], standoff=0.05,
                          max_slide=0.12)
    msg = scene.plan_scene(cmd, T, 0.0)
    arrow, line = msg.entities[0].arrows[0], msg.entities[0].lines[0]
    r, n = se3.transform_points(T, np.array([0.5, 0.1, 0.2])), se3.quat_rotate(T[3:], np.array([0.0, 0, 1]))
    start = np.array([arrow.pose.position.x, arrow.pose.position.y, arrow.pose.position.z])
    q = np.array([arrow.pose.orientation.x, arrow.pose.orientation.y, arrow.pose.orientation.z,
                  arrow.pose.orientation.w])
    tip = start + (arrow.shaft_length + arrow.head_length) * se3.quat_rotate(q, np.array([1.0, 0, 0]))
    assert np.allclose(tip, r, atol=1e-9) and np.allclose(start, r + 0.05 * n)
    end = np.array([[p.x, p.y, p.z] for p in line.points])
    assert np.allclose(end[0], r) and np.allclose(end[1], r + 0.12 * se3.quat_rotate(T[3:], np.array([1.0, 0, 0])))
    for v in (np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]), np.array([0, 0.6, -0.8])):  # the turn onto any axis
        assert np.allclose(se3.quat_rotate(scene._x_onto(v), np.array([1.0, 0, 0])), v)


def test_the_candidates_carry_their_score_and_what_the_planner_made_of_them():
    from selfcal_core.calibrate import Choice

    r = np.arange(15, dtype=np.float64).reshape(5, 3)
    # planned 1 (infeasible), 3 and 0 (both feasible): 3 taken
    choice = Choice(7, np.array([True, True, False, True, True]), np.array([0.5, 2.0, 0.0, 1.0, 0.25]), [1, 3, 0],
                    [3, 0], 3)
    f = codec.cloud_fields(scene.candidate_cloud(r, choice, 0.0))
    assert np.allclose(np.stack([f[a] for a in "xyz"], axis=1), r)
    assert [scene.CANDIDATE_STATES[int(s)] for s in f["state"]] == ["feasible", "infeasible", "excluded", "chosen",
                                                                    "weighed"]
    assert f["score"].tolist() == [0.5, 2.0, 0.0, 1.0, 0.25] and f["action"].tolist() == [7] * 5
    unscored = codec.cloud_fields(scene.candidate_cloud(r, Choice(1, np.ones(5, bool), None, [4], [4], 4), 0.0))
    assert unscored["score"].tolist() == [0.0] * 5 and unscored["state"].tolist() == [1, 1, 1, 1, 3]
    # nothing could be planned: no candidate is shown as chosen
    failed = codec.cloud_fields(scene.candidate_cloud(r, Choice(2, np.ones(5, bool), None, [0, 2]), 0.0))
    assert failed["state"].tolist() == [2, 1, 2, 1, 1]


def test_contacts_carry_the_filters_distances_as_residuals(robot):
    class Distances:  # the FilterModel's distances, a known function here
        def distances(self, T_world_base, T_base_ee):
            return np.asarray(T_base_ee)[:, 2][None] - 0.5

    h = scene.ContactHistory(robot.tip_ee)
    G = robot.fk(np.stack([robot.q_neutral] * 3))
    G[:, 2] += [0.0, 0.01, 0.02]
    h.add(1, G[:2], np.array([1, 0]))
    h.add(2, G[2:], np.array([1]))
    T = se3.pose_from_xyz_rpy([0.1, 0.2, 0.3, 0, 0, 0.5])
    cloud = h.cloud(Distances(), T, 0.0)
    raw = np.frombuffer(cloud.data, dtype=np.float32).reshape(3, -1)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "residual_mm", "contact", "action"]
    tips = se3.transform_points(T, se3.transform_points(G, robot.tip_ee))
    assert np.allclose(raw[:, :3], tips, atol=1e-6)
    assert np.allclose(raw[:, 3], [1e3 * (G[0, 2] - 0.5), 0.0, 1e3 * (G[2, 2] - 0.5)], atol=1e-3)
    assert raw[:, 4].tolist() == [1, 0, 1] and raw[:, 5].tolist() == [1, 1, 2]


@pytest.mark.slow
def test_the_recordings_foxglove_topics_decode_with_their_embedded_schemas_and_join_up(launched_run):
    """Decoded as Foxglove decodes them (the schema the MCAP embeds, not selfcal's code), every
    message of a well-known schema equals what foxglove_schemas_protobuf reads; the frames form one
    tree from `world` to every link the scene draws."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    out, _, _ = launched_run
    seen, frames, entity_frames = {}, {}, set()
    with open(out / "run.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not schema.name.startswith("foxglove."):
                continue
            pool = descriptor_pool.DescriptorPool()
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            for fd in fds.file:
                pool.Add(fd)
            embedded = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            topic = topics.recorded_topic(channel.topic)
            ours = topic.message.FromString(message.data)
            assert embedded.FromString(message.data).SerializeToString(deterministic=True) == \
                ours.SerializeToString(deterministic=True)
            seen[topic.name] = schema.name
            for tf in getattr(ours, "transforms", [ours] if schema.name == "foxglove.FrameTransform" else []):
                frames[tf.child_frame_id] = tf.parent_frame_id
            entity_frames |= {e.frame_id for e in getattr(ours, "entities", [])}
    assert seen == {"estimator/tf": "foxglove.FrameTransform", "estimator/particles": "foxglove.PointCloud",
                    "estimator/contacts": "foxglove.PointCloud", "run/scene": "foxglove.SceneUpdate",
                    "run/truth": "foxglove.FrameTransform", "robot/links": "foxglove.FrameTransforms",
                    "planner/plan": "foxglove.SceneUpdate", "planner/candidates": "foxglove.PointCloud"}

    def root(frame):
        while frame in frames:
            frame = frames[frame]
        return frame

    assert frames[scene.BASE_FRAME] == "world" and frames["base_truth"] == "world"
    assert entity_frames - {"world"} and all(root(f) == "world" for f in entity_frames)
