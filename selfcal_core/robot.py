"""The robot: forward kinematics Gamma(q) (pinocchio), damped-least-squares IK, and the
end-effector geometry -- an exact surface mesh and the L-point cloud P^e used by the filter.

Gamma(q) is T_base_ee: the pose of the end-effector body frame X^e in the base frame X^b."""

from __future__ import annotations

import hashlib
import logging
import os
import sys
from dataclasses import dataclass, field

import numpy as np
import trimesh

from . import se3
from .cloud import EndEffectorCloud
from .config import RobotConfig
from .environment import cache_dir, from_cache, load_mesh_file

log = logging.getLogger(__name__)

IK_STALL = 10  # iterations over which an IK seed must gain 1% (RobotModel.ik)
# rad an IK solution keeps from every joint limit: a plan at the limit drives the joint against
# its stop, which joint torques read as a touch, and more than the skill's joint_limit_stop
IK_LIMIT_MARGIN = 0.05

__all__ = ["EXAMPLE_ROBOTS", "EndEffectorCloud", "RobotModel", "SelfCollision", "example_robot_urdf", "fr3_urdf",
           "readable_mesh", "resolve_urdf", "sample_even_points", "tip_point", "urdf_root_link", "urdf_text"]


def _example_robot_data_share() -> str:
    """The folder that `package://example-robot-data/...` URIs resolve against (the cmeel wheel
    installs it under site-packages/cmeel.prefix/share)."""
    for entry in [*sys.path, sys.prefix]:
        for cand in (os.path.join(entry, "cmeel.prefix", "share"), os.path.join(entry, "share")):
            if os.path.isdir(os.path.join(cand, "example-robot-data", "robots")):
                return cand
    raise FileNotFoundError(
        "example-robot-data is not installed (pip install example-robot-data): it provides the default Panda URDF"
    )


# robot.urdf's built-in names for URDFs of example-robot-data (robots/...)
EXAMPLE_ROBOTS = {
    "": "panda_description/urdf/panda.urdf",  # the Franka Panda, the default
    "ur5": "ur_description/urdf/ur5_gripper.urdf",  # with its two-finger gripper (tool0's boxes)
    "xarm7": "xarm_description/urdf/xarm7.urdf",  # the UFactory xArm 7, no hand: a tool from robot.ee_mesh
    "kinova": "kinova_description/robots/kinova.urdf",  # a Kinova Jaco 2 (6 joints), its two fingers open
}


def example_robot_urdf(name: str) -> tuple[str, str]:
    """(urdf path, package dir) of EXAMPLE_ROBOTS[name], shipped by example-robot-data."""
    share = _example_robot_data_share()
    return os.path.join(share, "example-robot-data", "robots", EXAMPLE_ROBOTS[name]), share


def fr3_urdf() -> str:
    """The built-in Franka FR3 (selfcal_core/assets/fr3: franka_description's, via franky-sim;
    its meshes resolve as package://fr3/)."""
    return os.path.join(os.path.dirname(__file__), "assets", "fr3", "fr3.urdf")


def resolve_urdf(config: RobotConfig) -> tuple[str, list[str]]:
    """(URDF path, package dirs) of robot.urdf: "fr3", a name of EXAMPLE_ROBOTS ("" the Panda),
    or a file."""
    if config.urdf == "fr3":
        return fr3_urdf(), [os.path.dirname(os.path.dirname(fr3_urdf())), *config.package_dirs]
    if config.urdf in EXAMPLE_ROBOTS:
        urdf, share = example_robot_urdf(config.urdf)
        return urdf, [share, *config.package_dirs]
    if not os.path.isfile(config.urdf):
        raise FileNotFoundError(f"robot.urdf: no such file {config.urdf!r}")
    return config.urdf, list(config.package_dirs)


def urdf_text(path: str, package_dirs=()) -> str:
    """The URDF at `path` as selfcal models it: a continuous joint becomes a revolute one within
    its <limit> (within +-2 pi where it gives none), so that every joint has one angle (pinocchio
    would give it cos and sin: nq != nv) and the planner keeps the cable-wound wrist from turning
    without end; mesh paths become absolute (package:// URIs resolved against `package_dirs`),
    so that the text loads from anywhere, and a Collada collision mesh becomes its STL
    (readable_mesh), so that pinocchio, trimesh and MuJoCo all read the same triangles."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    for joint in root.iter("joint"):
        if joint.get("type") == "continuous":
            joint.set("type", "revolute")
            limit = joint.find("limit")
            if limit is None:
                limit = ET.SubElement(joint, "limit", effort="0", velocity="0")
            if limit.get("lower") is None or limit.get("upper") is None:
                limit.set("lower", repr(-2.0 * np.pi))
                limit.set("upper", repr(2.0 * np.pi))
    here = os.path.dirname(os.path.abspath(path))
    collision = {id(m) for c in root.iter("collision") for m in c.iter("mesh")}
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name.startswith("package://"):
            found = [os.path.join(d, name[len("package://"):]) for d in package_dirs]
            name = next((f for f in found if os.path.isfile(f)), name)
        elif name and "://" not in name and not os.path.isabs(name):
            name = os.path.join(here, name)
        if id(mesh) in collision and os.path.isfile(name):  # (visual meshes: no reader here needs them)
            name = readable_mesh(name)
        mesh.set("filename", name)
    return ET.tostring(root, encoding="unicode")


def readable_mesh(path: str) -> str:
    """`path`, or for a Collada mesh (.dae) the path of its STL in the cache: example-robot-data's
    Kinova ships Collada, which pinocchio reads through assimp but MuJoCo and trimesh do not. The
    STL holds the triangles as assimp reads them (coal's mesh loader, pinocchio's own) scaled by
    the file's <unit meter=...>, as RViz shows them (assimp itself drops the unit; the up axis is
    ignored, as RViz and pinocchio do), made once per file content."""
    if not path.lower().endswith(".dae"):
        return path
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    stem = os.path.splitext(os.path.basename(path))[0]
    out = os.path.join(cache_dir(), "meshes", f"{stem}-{digest}.stl")

    def convert() -> str:
        import coal

        metres = _collada_unit(path)  # first: a broken file gets this short message, not assimp's
        try:
            bvh = coal.MeshLoader().load(path, np.ones(3))
        except Exception as exc:  # coal raises plain exceptions
            raise ValueError(f"mesh {path!r} could not be read: {exc}") from None
        tris = [bvh.tri_indices(i) for i in range(bvh.num_tris)]
        faces = np.array([[t[0], t[1], t[2]] for t in tris], dtype=np.int64).reshape(-1, 3)
        mesh = trimesh.Trimesh(np.asarray(bvh.vertices(), dtype=np.float64) * metres, faces, process=False)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        tmp = out + f".tmp{os.getpid()}.stl"
        mesh.export(tmp)
        os.replace(tmp, out)  # atomic: a reader never sees half a file
        return out

    return from_cache(out, lambda: out, convert)


def _collada_unit(path: str) -> float:
    """Metres per unit of a Collada file (its <asset><unit meter=...>, 1 where it gives none)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"mesh {path!r} is not a Collada (XML) file: {exc}") from None
    unit = next((e for e in root.iter() if e.tag.rsplit("}", 1)[-1] == "unit"), None)
    try:
        meter = float(unit.get("meter", "1")) if unit is not None else 1.0
    except ValueError:
        meter = float("nan")
    if not (np.isfinite(meter) and meter > 0):
        raise ValueError(f"mesh {path!r}: <unit meter={unit.get('meter')!r}> is not a positive number")
    return meter


def _links_hanging_from(model, frame: str) -> set[str]:
    """Names of the links (body frames) of a pinocchio model at or below `frame`."""
    import pinocchio as pin

    top = model.getFrameId(frame)
    out = set()
    for i, f in enumerate(model.frames):
        j = i
        while j not in (0, top):
            j = model.frames[j].parentFrame
        if j == top and f.type == pin.FrameType.BODY:
            out.add(f.name)
    return out


def urdf_root_link(config: RobotConfig) -> str:
    """The name of the robot's root link (the base frame the calibration's T_world_base ends in)."""
    import xml.etree.ElementTree as ET

    path = resolve_urdf(config)[0]
    robot = ET.parse(path).getroot()
    children = {j.find("child").get("link") for j in robot.iter("joint") if j.find("child") is not None}
    roots = [link.get("name") for link in robot.iter("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ValueError(f"robot.urdf {path!r} has {len(roots)} root links ({roots}), expected one")
    return roots[0]


def sample_even_points(mesh: trimesh.Trimesh, count: int, seed: int = 0, oversample: int = 40) -> np.ndarray:
    """`count` points spread evenly over a surface: a dense area-uniform sample thinned by
    farthest-point sampling (deterministic for a seed). Returns (count, 3) float64."""
    rng = np.random.default_rng(seed)
    dense, _ = trimesh.sample.sample_surface(mesh, count * oversample, seed=rng)
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = 0
    d2 = np.sum((dense - dense[0]) ** 2, axis=1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(d2))
        d2 = np.minimum(d2, np.sum((dense - dense[chosen[i]]) ** 2, axis=1))
    return dense[chosen]


@dataclass
class RobotModel:
    """Kinematics and end-effector geometry of one arm. Build with `RobotModel.load(config)`."""

    config: RobotConfig
    model: object  # pinocchio.Model, fingers and other locked joints removed
    data: object
    ee_frame_id: int
    ee_mesh: trimesh.Trimesh  # hand + closed fingers, one watertight surface, in the ee frame
    cloud: EndEffectorCloud
    q_lower: np.ndarray
    q_upper: np.ndarray
    q_neutral: np.ndarray
    tip_ee: np.ndarray  # (3,) m, the point that leads along the approach axis (finger tips)
    T_base_home: np.ndarray  # (7,) the hand at q_neutral, where actions start and end
    urdf_path: str = ""
    package_dirs: tuple[str, ...] = ()
    payload_mass: float = 0.0  # kg of ee_links (below a wrist F/T sensor), from the URDF
    payload_com_ee: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) m, its centre of mass
    # surface samples of the arm's moving links (not the end effector): (joint index, (P, 3)
    # points in that joint's frame), for the planner's check that the arm clears the object
    arm_points: tuple = ()
    # the links' surfaces for viewers: (frame id, link name, mesh in that link's frame); the end
    # effector as ee_mesh in the ee frame
    link_meshes: tuple = ()
    tool_mesh: trimesh.Trimesh | None = None  # robot.ee_mesh placed in the ee frame, when given
    self_collision: "SelfCollision | None" = None  # the hand against the arm's own links
    # the links a wrist sensor at ee_frame feels: ee_frame's link and those hanging from it
    sensed_links: frozenset = frozenset()
    _rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @staticmethod
    def load(config: RobotConfig) -> "RobotModel":
        import pinocchio as pin

        urdf, package_dirs = resolve_urdf(config)
        try:
            text = urdf_text(urdf, package_dirs)
            full = pin.buildModelFromXML(text)
            collision = pin.buildGeomFromUrdfString(full, text, pin.GeometryType.COLLISION, package_dirs=package_dirs)
        except Exception as exc:  # pinocchio raises plain exceptions with long messages
            raise ValueError(f"robot.urdf {urdf!r} could not be loaded: {exc}") from exc
        if full.nq != full.nv:
            raise ValueError(f"robot.urdf {urdf!r}: {full.nq} joint coordinates for {full.nv} velocities; selfcal "
                             f"models arms of revolute and prismatic joints (no floating or planar joint)")
        names = list(full.names)
        for joint in config.locked_joints:
            if joint not in names:
                raise ValueError(f"robot.locked_joints: {joint!r} is not a joint of {urdf} (joints: {names[1:]})")
        q_ref = pin.neutral(full)
        for joint, value in config.locked_joints.items():
            q_ref[full.joints[full.getJointId(joint)].idx_q] = value
        lock_ids = [full.getJointId(j) for j in config.locked_joints]
        model, collision = pin.buildReducedModel(full, collision, lock_ids, q_ref)
        if not model.existFrame(config.ee_frame):
            raise ValueError(f"robot.ee_frame: {config.ee_frame!r} is not a frame of {urdf}")
        links = [f.name for f in full.frames if f.type == pin.FrameType.BODY]
        for link in config.ee_links:
            if link not in links:
                raise ValueError(f"robot.ee_links: {link!r} is not a link of {urdf} (links: {links})")
        sensed = _links_hanging_from(full, config.ee_frame)
        for link in config.ee_links:
            if link not in sensed:
                raise ValueError(f"robot.ee_links: {link!r} does not hang from robot.ee_frame {config.ee_frame!r}, "
                                 f"so a wrist sensor there would not feel a touch on it (links from "
                                 f"{config.ee_frame!r} on: {sorted(sensed)})")
        shaped = {full.frames[g.parentFrame].name for g in collision.geometryObjects}
        for link in sorted((sensed & shaped) - set(config.ee_links)):
            log.warning("robot.ee_links leaves out %r, which hangs from robot.ee_frame %r: the wrist sensor feels "
                        "a touch on it, the filter does not model one", link, config.ee_frame)
        data = model.createData()
        ee_id = model.getFrameId(config.ee_frame)
        tool = _tool_mesh(config)
        ee_mesh = _ee_mesh(model, data, collision, ee_id, config.ee_links, urdf, tool)
        pts = sample_even_points(ee_mesh, config.ee_points, seed=config.ee_points_seed)
        cloud = EndEffectorCloud.from_points(pts, config.cluster_size)
        lo, hi = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        if config.q_home and len(config.q_home) != model.nq:
            raise ValueError(f"robot.q_home has {len(config.q_home)} values, the arm has {model.nq} joints")
        q0 = np.clip(np.asarray(config.q_home, dtype=np.float64), lo, hi) if config.q_home else 0.5 * (lo + hi)
        mass, com = _payload(full, q_ref, config.ee_frame, config.ee_links, urdf)
        robot = RobotModel(config, model, data, ee_id, ee_mesh, cloud, lo, hi, q0,
                           tip_point(ee_mesh, config.approach_axis_ee), np.zeros(7), urdf, tuple(package_dirs),
                           mass, com, _arm_points(model, collision, config.ee_links, urdf))
        robot.tool_mesh = tool
        robot.sensed_links = frozenset(sensed)
        robot.self_collision = SelfCollision(model, collision, config.ee_links, ee_id, tool, q0,
                                             config.self_clearance, urdf)
        robot.link_meshes = _link_meshes(model, collision, config.ee_links, urdf) + (
            (ee_id, config.ee_frame, ee_mesh),)
        robot.T_base_home = robot.fk(q0)  # fk needs the assembled model
        return robot

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Gamma(q): T_base_ee (..., 7) for joint angles q (..., nq), rad."""
        import pinocchio as pin

        q = np.asarray(q, dtype=np.float64)
        flat = q.reshape(-1, self.nq)
        out = np.empty((len(flat), 7))
        for i, qi in enumerate(flat):
            pin.framesForwardKinematics(self.model, self.data, qi)
            out[i] = pin.SE3ToXYZQUAT(self.data.oMf[self.ee_frame_id])
        return out.reshape(q.shape[:-1] + (7,))

    def fk_rotation_translation(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gamma(q) of one configuration as (R (3, 3), p (3,)): the fast path for 1 kHz loops."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        M = self.data.oMf[self.ee_frame_id]
        return M.rotation.copy(), M.translation.copy()

    def link_poses(self, q: np.ndarray) -> np.ndarray:
        """(len(link_meshes), 7) T_base_link of each of link_meshes at q (nq,), rad."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        return np.array([pin.SE3ToXYZQUAT(self.data.oMf[f]) for f, _, _ in self.link_meshes])

    def arm_points_base(self, q: np.ndarray) -> np.ndarray:
        """(P, 3) surface samples of the arm's links (end effector excluded) at q, base frame, m."""
        import pinocchio as pin

        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        out = [pts @ self.data.oMi[j].rotation.T + self.data.oMi[j].translation for j, pts in self.arm_points]
        return np.concatenate(out) if out else np.zeros((0, 3))

    def body_points_base(self, q: np.ndarray) -> np.ndarray:
        """(P + L, 3) the arm's surface samples (arm_points_base) and the hand's cloud at q, base
        frame, m: every part of the arm that may meet the object."""
        R, p = self.fk_rotation_translation(q)
        return np.concatenate([self.arm_points_base(q), self.cloud.points @ R.T + p])

    def self_violation(self, path: np.ndarray) -> tuple[int, tuple[str, str, float]] | None:
        """(index, (hand link, arm link, distance m)) of the first posture of a joint path (K, nq)
        or posture (nq,) where the hand comes nearer its own arm than robot.self_clearance, or
        None (also for a model built without collision geometry)."""
        return None if self.self_collision is None else self.self_collision.first_violation(path)

    def ik(
        self,
        T_base_ee: np.ndarray,
        q_seed: np.ndarray | None = None,
        restarts: int = 6,
        iters: int = 80,
        tol: float = 1e-5,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray | None:
        """Joint angles reaching T_base_ee within tol (m and rad), or None. Damped least squares
        clamped IK_LIMIT_MARGIN inside the joint limits, from q_seed, then from random restarts
        (drawn from rng, else the model's own generator, which every caller shares).
        A seed whose error shrank by less than 1% over the last IK_STALL iterations is given up:
        it is stuck at a joint limit or the pose is out of reach, and the planner asks for many
        such poses."""
        import pinocchio as pin

        target = pin.XYZQUATToSE3(np.asarray(T_base_ee, dtype=np.float64))
        seeds = [self.q_neutral if q_seed is None else np.asarray(q_seed, dtype=np.float64)]
        seeds += [(rng or self._rng).uniform(self.q_lower, self.q_upper) for _ in range(restarts)]
        damping = 1e-4 * np.eye(6)
        lower, upper = self.q_lower + IK_LIMIT_MARGIN, self.q_upper - IK_LIMIT_MARGIN
        for q in seeds:
            q = np.clip(q.copy(), lower, upper)
            errors = []
            for _ in range(iters):
                pin.framesForwardKinematics(self.model, self.data, q)
                err = pin.log6(self.data.oMf[self.ee_frame_id].actInv(target)).vector
                if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < tol:
                    return q
                errors.append(np.linalg.norm(err))
                if len(errors) > IK_STALL and errors[-1] > 0.99 * errors[-1 - IK_STALL]:
                    break
                J = pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame_id, pin.LOCAL)
                dq = J.T @ np.linalg.solve(J @ J.T + damping, err)
                q = np.clip(pin.integrate(self.model, q, dq), lower, upper)
        return None


def tip_point(ee_mesh: trimesh.Trimesh, approach_axis_ee) -> np.ndarray:
    """The point of the hand that leads along the approach axis (the finger tips), ee frame:
    the farthest extent along the axis, laterally centred on the vertices there."""
    a = np.asarray(approach_axis_ee, dtype=np.float64)
    a /= np.linalg.norm(a)
    v = np.asarray(ee_mesh.vertices)
    proj = v @ a
    c = v[proj > proj.max() - 1e-3].mean(axis=0)
    return a * proj.max() + (c - (c @ a) * a)


def _payload(full, q_ref, ee_frame: str, ee_links, urdf: str) -> tuple[float, np.ndarray]:
    """Mass (kg) and centre of mass (ee frame, m) of the ee_links from the URDF's <inertial>
    elements (pinocchio merges fixed links into their joint's inertia, so read them directly)."""
    import xml.etree.ElementTree as ET

    import pinocchio as pin

    data = full.createData()
    pin.framesForwardKinematics(full, data, q_ref)
    T_ee_base = data.oMf[full.getFrameId(ee_frame)].inverse()
    mass, moment = 0.0, np.zeros(3)
    for link in ET.parse(urdf).getroot().iter("link"):
        inertial = link.find("inertial")
        if link.get("name") not in ee_links or inertial is None or not full.existFrame(link.get("name")):
            continue
        m = float(inertial.find("mass").get("value"))
        origin = inertial.find("origin")
        c_link = np.array([float(x) for x in origin.get("xyz", "0 0 0").split()]) if origin is not None else np.zeros(3)
        T_ee_link = T_ee_base * data.oMf[full.getFrameId(link.get("name"))]
        mass += m
        moment += m * (T_ee_link.rotation @ c_link + T_ee_link.translation)
    return mass, (moment / mass if mass > 0 else np.zeros(3))


class SelfCollision:
    """The hand against the arm's own links, as MuJoCo collides them: the convex hull of each
    collision geometry (ee_links' and the tool's for the hand) in a pinocchio geometry model,
    distances by coal's GJK (~0.1 ms a posture). Checked are the (hand link, arm link) pairs of
    links on different joints whose hulls are apart at q_neutral; those that already touch there
    (a link and the one it hangs from, a hull wider than its link) are `overlapping`, as an SRDF
    disables them. Each pair must keep `clearance` (m), or half of what it keeps at q_neutral
    where that is less: the planner plans no posture closer, the driver refuses a path through
    one."""

    def __init__(self, model, collision, ee_links, ee_id: int, tool: trimesh.Trimesh | None,
                 q_neutral: np.ndarray, clearance: float, urdf: str):
        import pinocchio as pin

        self.model, self.geometry = model, pin.GeometryModel()
        links: list[str] = []  # per geometry object: the link, the ee frame's name for the tool
        hand: list[bool] = []
        for g in collision.geometryObjects:
            try:
                mesh = _geometry_mesh(g, urdf)
            except ValueError:
                continue  # an unsupported shape only weakens the check
            self.geometry.addGeometryObject(pin.GeometryObject(g.name, g.parentJoint, g.parentFrame, g.placement,
                                                               _convex(mesh)))
            links.append(model.frames[g.parentFrame].name)
            hand.append(links[-1] in ee_links)
        if tool is not None:
            ee = model.frames[ee_id]
            self.geometry.addGeometryObject(pin.GeometryObject("tool", ee.parentJoint, ee_id, ee.placement,
                                                               _convex(tool)))
            links.append(ee.name)
            hand.append(True)
        objects = self.geometry.geometryObjects
        for i in range(len(links)):
            for j in range(len(links)):  # (links on one joint move as one body)
                if hand[i] and not hand[j] and objects[i].parentJoint != objects[j].parentJoint:
                    self.geometry.addCollisionPair(pin.CollisionPair(i, j))
        self.data, self._geometry_data = model.createData(), pin.GeometryData(self.geometry)
        at_home = self.distances(q_neutral)
        link_pairs = [(links[p.first], links[p.second]) for p in self.geometry.collisionPairs]
        apart: dict[tuple[str, str], float] = {}
        for pair, d in zip(link_pairs, at_home):
            apart[pair] = min(apart.get(pair, np.inf), float(d))
        self.overlapping = tuple(sorted(pair for pair, d in apart.items() if d <= 0.0))
        self.pairs = tuple(sorted(pair for pair, d in apart.items() if d > 0.0))
        for k in reversed(range(len(link_pairs))):
            if link_pairs[k] in self.overlapping:
                self.geometry.removeCollisionPair(self.geometry.collisionPairs[k])
        self._geometry_data = pin.GeometryData(self.geometry)
        self._link_pairs = [(links[p.first], links[p.second]) for p in self.geometry.collisionPairs]
        self.required = np.array([min(clearance, 0.5 * apart[pair]) for pair in self._link_pairs])

    def distances(self, q: np.ndarray) -> np.ndarray:
        """(pairs,) m, the hulls' distance (negative: penetration) of each checked geometry pair
        at q (nq,), rad."""
        import pinocchio as pin

        pin.computeDistances(self.model, self.data, self.geometry, self._geometry_data, np.asarray(q, dtype=np.float64))
        return np.array([r.min_distance for r in self._geometry_data.distanceResults])

    def violation(self, q: np.ndarray) -> tuple[str, str, float] | None:
        """(hand link, arm link, distance m) of the pair nearest to breaking its clearance at q
        (nq,), rad, where one does; else None."""
        if not self._link_pairs:
            return None
        short = self.distances(q) - self.required
        k = int(np.argmin(short))
        return None if short[k] >= 0.0 else (*self._link_pairs[k], float(short[k] + self.required[k]))

    def first_violation(self, path: np.ndarray) -> tuple[int, tuple[str, str, float]] | None:
        """(index, violation) of the first posture of the joint path (K, nq) that breaks a
        clearance, or None."""
        for k, q in enumerate(np.asarray(path, dtype=np.float64).reshape(-1, self.model.nq)):
            v = self.violation(q)
            if v is not None:
                return k, v
        return None


def _convex(mesh: trimesh.Trimesh):
    """coal's convex shape of the mesh's hull. (coal's own hull of a mesh's vertices keeps the
    mesh's triangles for its support search, which then stops short on a concave mesh: 17 cm for
    a penetration of 1.5 cm, UR5 forearm against the gripper.)"""
    import coal

    hull = mesh.convex_hull
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(hull.faces), len(hull.vertices))
    bvh.addVertices(np.asarray(hull.vertices, dtype=np.float64))
    bvh.addTriangles(np.asarray(hull.faces, dtype=np.int64))
    bvh.endModel()
    bvh.buildConvexRepresentation(False)
    return bvh.convex


def _arm_points(model, collision, ee_links, urdf: str, per_link: int = 80) -> tuple:
    """Even samples of the collision geometry of links moved by the second joint onwards (the
    base and the first link sit where the robot was put), except the end effector's."""
    out = []
    for g in collision.geometryObjects:
        if model.frames[g.parentFrame].name in ee_links or g.parentJoint < 2:
            continue
        try:
            mesh = _geometry_mesh(g, urdf)
        except ValueError:
            continue  # an unsupported shape only weakens the check
        pts = sample_even_points(mesh, per_link, seed=0, oversample=10)
        out.append((int(g.parentJoint), pts @ g.placement.rotation.T + g.placement.translation))
    return tuple(out)


def _link_meshes(model, collision, ee_links, urdf: str) -> tuple:
    """(frame id, link name, mesh in the link's frame) of every link with collision geometry but
    the end effector's, the shapes of one link merged."""
    parts: dict[int, list[trimesh.Trimesh]] = {}
    for g in collision.geometryObjects:
        link = model.frames[g.parentFrame]
        if link.name in ee_links:
            continue
        try:
            m = _geometry_mesh(g, urdf)
        except ValueError:
            continue  # a shape viewers cannot be shown: the link is drawn without it
        m.apply_transform((link.placement.inverse() * g.placement).homogeneous)  # joint frame -> link frame
        parts.setdefault(int(g.parentFrame), []).append(m)
    return tuple((f, model.frames[f].name, trimesh.util.concatenate(ms)) for f, ms in sorted(parts.items()))


def _geometry_mesh(geom, urdf: str) -> trimesh.Trimesh:
    g = geom.geometry
    kind = type(g).__name__
    if kind == "Box":
        return trimesh.creation.box(extents=2.0 * np.asarray(g.halfSide))
    if kind == "Cylinder":
        return trimesh.creation.cylinder(radius=g.radius, height=2.0 * g.halfLength, sections=32)
    if kind == "Sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=g.radius)
    if geom.meshPath and os.path.isfile(geom.meshPath):
        m = trimesh.load(geom.meshPath, force="mesh")
        m.apply_scale(np.asarray(geom.meshScale))
        return m
    raise ValueError(f"{urdf}: collision geometry {geom.name!r} of type {kind} is not supported for the end-effector")


def builtin_probe() -> trimesh.Trimesh:
    """robot.ee_mesh "probe": a 12 cm rod of 8 mm radius with a 1 cm ball at its end, along +z
    from the origin (a touch probe's stylus)."""
    rod = trimesh.creation.cylinder(radius=0.008, height=0.12, sections=32)
    rod.apply_translation([0.0, 0.0, 0.06])
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    ball.apply_translation([0.0, 0.0, 0.12])
    return trimesh.boolean.union([rod, ball], engine="manifold")


def _tool_mesh(config: RobotConfig) -> trimesh.Trimesh | None:
    """robot.ee_mesh (validated as an object's mesh file, or "probe": builtin_probe) placed in
    the ee frame by ee_mesh_pose."""
    if not config.ee_mesh:
        return None
    try:
        mesh = builtin_probe() if config.ee_mesh == "probe" else load_mesh_file(config.ee_mesh)
    except ValueError as exc:
        raise ValueError(f"robot.ee_mesh: {exc}") from None
    mesh.apply_transform(se3.as_matrix(se3.pose_from_xyz_rpy(np.asarray(config.ee_mesh_pose, dtype=np.float64))))
    return mesh


def _closed_pieces(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    """`mesh` without its open fragments: some exported meshes carry stray triangles (the
    Kinova's hand has four of a few hundredths of a mm^2) beside the closed shells, and only
    what encloses a volume can join the hand's union. Refused when no piece is closed."""
    if mesh.is_watertight:
        return mesh
    pieces = mesh.split(only_watertight=False)
    closed = [p for p in pieces if p.is_watertight]
    if not closed:
        raise ValueError(f"{what} is not a closed surface (no piece of it encloses a volume)")
    open_area = mesh.area - sum(p.area for p in closed)
    log.info("%s: %d open pieces (%.2g mm^2) left out of the hand", what, len(pieces) - len(closed), open_area * 1e6)
    return trimesh.util.concatenate(closed)


def _ee_mesh(model, data, collision, ee_id: int, ee_links, urdf: str, tool: trimesh.Trimesh | None = None
             ) -> trimesh.Trimesh:
    """Union of the collision geometry of `ee_links` and the tool (in the ee frame already),
    expressed in the ee frame."""
    import manifold3d
    import pinocchio as pin

    q = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q)
    cdata = collision.createData()
    pin.updateGeometryPlacements(model, data, collision, cdata, q)
    T_ee_base = data.oMf[ee_id].inverse()
    parts = []
    for i, g in enumerate(collision.geometryObjects):
        if model.frames[g.parentFrame].name not in ee_links:
            continue
        m = _closed_pieces(_geometry_mesh(g, urdf), f"{urdf}: collision geometry {g.name!r}")
        m.apply_transform((T_ee_base * cdata.oMg[i]).homogeneous)
        parts.append(m)
    if tool is not None:
        parts.append(tool)
    if not parts:
        raise ValueError(f"robot.ee_links {list(ee_links)} carry no collision geometry in {urdf} (and no "
                         f"robot.ee_mesh is given)")
    parts = [manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(m.vertices, dtype=np.float32),
                                                 tri_verts=np.asarray(m.faces, dtype=np.uint32))) for m in parts]
    union = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)
    out = union.to_mesh()
    # unprocessed: shells that touch along an edge share no vertex there, and merging them would
    # make that edge non-manifold
    mesh = trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], dtype=np.float64), np.asarray(out.tri_verts),
                           process=False)
    if mesh.is_empty or not mesh.is_watertight:
        raise ValueError(f"the end-effector union of {list(ee_links)} in {urdf} is not a closed surface")
    return mesh
