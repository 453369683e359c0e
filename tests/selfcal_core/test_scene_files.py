import numpy as np
import pytest
import trimesh

from selfcal_core import se3
from selfcal_core.objects import BUILTIN_OBJECTS
from selfcal_core.scene import BUILTIN_SCENES, load_scene


def test_the_builtin_workcell_is_the_table_with_a_box_and_a_post_on_it():
    scene = load_scene("workcell")
    env = scene.env
    assert env.name == "workcell" and env.mesh.is_watertight and "workcell" in BUILTIN_SCENES
    # exact convex parts: the table's, the box and the post
    assert len(env.convex_parts) == len(BUILTIN_OBJECTS["table"].convex_parts()) + 2
    np.testing.assert_allclose(scene.T_world_base_default, BUILTIN_OBJECTS["table"].default_T_world_base)
    # the box's top 10 cm boxes 4.5 cm above the table top (0.75 m), the post's 7 cm higher; both stand on it
    box_top = np.array([[-0.35, 0.0, 0.846]])
    post_top = np.array([[-0.20, -0.25, 0.866]])
    beside = np.array([[-0.10, 0.20, 0.751]])
    d = trimesh.proximity.signed_distance(env.mesh, np.concatenate([box_top, post_top, beside]))
    np.testing.assert_allclose(-d, [0.001, 0.001, 0.001], atol=2e-4)  # trimesh: > 0 inside
    assert env.mesh.contains([[-0.35, 0.0, 0.76], [-0.20, -0.25, 0.76]]).all()  # no gap under them
    # the box is turned by 0.3 rad about z: its corner lies where the turned box has it
    corner = se3.transform_points(se3.pose_from_xyz_rpy([-0.35, 0.0, 0.795, 0, 0, 0.3]), np.array([0.0999, 0.0749, 0]))
    assert env.mesh.contains(corner[None])[0]


def test_a_user_scene_places_built_ins_mesh_files_and_primitives_in_one_frame(tmp_path):
    (tmp_path / "parts").mkdir()
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(tmp_path / "parts" / "cube.stl")
    (tmp_path / "cell.toml").write_text(
        'robot_base = [-0.6, 0.0, 0.55, 0.0, 0.0, 0.1]\n'
        '[[object]]\nmesh = "shelf"\npose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n'
        '[[object]]\nmesh = "parts/cube.stl"\npose = [0.0, 0.7, 0.05, 0.0, 0.0, 0.0]\n'
        '[[object]]\ncylinder = [0.05, 0.3]\npose = [0.0, -0.7, 0.15, 0.0, 0.0, 0.0]\n')
    scene = load_scene(str(tmp_path / "cell.toml"))
    assert scene.env.name == "cell" and scene.env.mesh.is_watertight
    np.testing.assert_allclose(se3.xyz_rpy_from_pose(scene.T_world_base_default), [-0.6, 0.0, 0.55, 0, 0, 0.1],
                               atol=1e-12)
    assert scene.env.mesh.contains([[0.0, 0.7, 0.05], [0.0, -0.7, 0.15]]).all()
    assert scene.env.convex_parts == ()  # a mesh file among them: collision_parts decomposes the union
    # the same scene with the file's absolute path, from another folder
    (tmp_path / "elsewhere.toml").write_text(
        f'[[object]]\nmesh = "{tmp_path / "parts" / "cube.stl"}"\npose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n')
    moved = load_scene(str(tmp_path / "elsewhere.toml"))
    assert moved.T_world_base_default is None and np.isclose(moved.env.mesh.volume, 1e-3)


@pytest.mark.parametrize("text, message", [
    ('[[object]]\nbox = [0.1, 0.1, 0.1]\npose = [0, 0, 0, 0, 0, 0]\ncolour = "red"\n',
     r"object 1: unknown key 'colour'"),
    ('robot = [0, 0, 0, 0, 0, 0]\n', r"unknown key 'robot' \(keys: name, robot_base, \[\[object\]\]\)"),
    ('name = "empty"\n', r"places no objects"),
    ('[[object]]\nbox = [0.1, 0.1, 0.1]\nmesh = "table"\npose = [0, 0, 0, 0, 0, 0]\n',
     r"object 1: expected exactly one of mesh, box, cylinder, got mesh, box"),
    ('[[object]]\nmesh = "table"\n', r"object 1: no pose"),
    ('[[object]]\nmesh = "table"\npose = [0, 0, 0]\n', r"object 1: pose = \[0, 0, 0\], expected 6 finite numbers"),
    ('[[object]]\nmesh = "table"\npose = [0, 0, 0, 0, 0, "x"]\n', r"expected 6 finite numbers"),
    ('[[object]]\nmesh = "table"\npose = [0, 0, 0, 0, 0, 0]\n[[object]]\nbox = [0.1, -0.1, 0.1]\n'
     'pose = [0, 0, 0, 0, 0, 0]\n', r"object 2: box = \[0.1, -0.1, 0.1\], expected sizes in metres over 0"),
    ('[[object]]\ncylinder = [0.1]\npose = [0, 0, 0, 0, 0, 0]\n', r"cylinder = \[0.1\], expected 2 .*radius and height"),
    ('[[object]]\nmesh = "nope.stl"\npose = [0, 0, 0, 0, 0, 0]\n', r"mesh file '.*nope.stl' does not exist"),
    ('[[object]]\nmesh = "workcell"\npose = [0, 0, 0, 0, 0, 0]\n', r"'workcell' is a scene; a scene holds objects"),
    ('robot_base = [0, 0]\n[[object]]\nmesh = "table"\npose = [0, 0, 0, 0, 0, 0]\n', r"robot_base = \[0, 0\]"),
    ('[[object\n', r"is not valid TOML"),
])
def test_a_bad_scene_file_is_refused_naming_the_file_and_the_entry(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"scene file '.*bad.toml'.*" + message):
        load_scene(str(path))


def test_an_unknown_source_names_what_is_known():
    with pytest.raises(ValueError, match=r"'sofa' is not a built-in object or scene \(table, .*, workcell\)"):
        load_scene("sofa")
    with pytest.raises(ValueError, match=r"scene file 'missing.toml' does not exist"):
        load_scene("missing.toml")
