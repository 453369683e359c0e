"""Runs in Rerun: `RunView` logs one run -- the environment, the arm's meshes at the measured joint
angles at the estimated (blue) and the true (grey) base pose, the particle cloud, the candidate
touches weighed for each action and the reference contact and slide chosen, the contact events
(contacts coloured by their residual on the object, blue 0 to red 4 mm and over; green: no
contact, as in Fig. 2a of the paper), and plots
of the errors, sigma_t, the criteria and the contacts -- on an `action` and a `time` timeline,
laid out by a blueprint (the 3D view large, the plots beside it). `view_recording` feeds it a
recorded MCAP (and the links' 10 Hz poses on the `time` timeline); `selfcal launch --rerun`
feeds it live messages.

Entities (world frame = the object's mesh frame):
  world/environment                  Mesh3D (static)
  world/estimate                     Transform3D T_world_base of the estimate after the action
  world/estimate/robot/<link>        Transform3D T_base_link at the action's last event, Mesh3D (static)
  world/estimate/contacts            Points3D, the tip at every event of the action
  world/truth, world/truth/robot/... the same at the simulated truth (when the run knows it)
  world/plan                         Transform3D, the estimate the action was planned from
  world/plan/reference               Arrows3D, r and n of the command; world/plan/slide the slide
  world/candidates                   Points3D, the candidate touches weighed for the action: by
                                     expected variance reduction (dark: least, yellow: most),
                                     grey those planned and infeasible, white the chosen one
  world/particles                    Points3D, the decimated particle cloud (base positions)
  plots/error/translation_cm, plots/error/rotation_rad, plots/sigma_scale,
  plots/criteria/{confident,stable,consistent}, plots/contacts   Scalars
"""

from __future__ import annotations

import logging
import os
import sys

import numpy as np

from selfcal_core import se3
from services.wire import codec
from services.wire.proto import selfcal_v1_pb2 as pb

__all__ = ["RunView", "no_display", "open_recording_stream", "residual_colors", "run_blueprint", "score_colors",
           "serve_web_viewer", "view_recording"]

log = logging.getLogger(__name__)

RED, GREEN, BLUE = (230, 40, 40), (40, 200, 70), (40, 110, 255)
LOW_SCORE, HIGH_SCORE, INFEASIBLE, CHOSEN = (60, 20, 110), (250, 220, 40), (110, 110, 110), (255, 255, 255)
FEASIBLE = (120, 200, 255)  # planned and feasible, but another took less robot time per score
RESIDUAL_FULL_SCALE_M = 0.004  # a contact this far off the object is drawn red (quality.residual_rms_max's default)
ARM_ALBEDO = {"world/estimate": [0.35, 0.6, 0.95], "world/truth": [0.62, 0.62, 0.65]}


def _blend(a: np.ndarray, low, high) -> np.ndarray:
    """(K, 3) uint8: the colour `low` at a = 0 to `high` at a = 1, a (K,) in [0, 1]."""
    a = np.asarray(a, dtype=np.float64)[:, None]
    return np.round((1 - a) * np.array(low) + a * np.array(high)).astype(np.uint8)


def score_colors(score: np.ndarray) -> np.ndarray:
    """(D, 3) uint8: dark violet at the lowest score, yellow at the highest."""
    score = np.asarray(score, dtype=np.float64)
    span = np.ptp(score) if len(score) else 0.0
    return _blend((score - score.min()) / span if span > 0 else np.ones(len(score)), LOW_SCORE, HIGH_SCORE)


def residual_colors(residual_m: np.ndarray) -> np.ndarray:
    """(J, 3) uint8: blue at 0, red at RESIDUAL_FULL_SCALE_M and beyond, either sign."""
    return _blend(np.clip(np.abs(np.asarray(residual_m, dtype=np.float64)) / RESIDUAL_FULL_SCALE_M, 0.0, 1.0),
                  BLUE, RED)


def run_blueprint(truth: bool):
    """The layout: the 3D view large, the plots in a column beside it (errors only with a truth),
    on the action timeline (the arm's motion is on `time`)."""
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(origin="plots/sigma_scale", name="sigma_t / sigma_0"),
             rrb.TimeSeriesView(origin="plots/criteria", name="criteria C S V"),
             rrb.TimeSeriesView(origin="plots/contacts", name="contacts per action")]
    if truth:
        plots.insert(0, rrb.TimeSeriesView(origin="plots/error", name="error against the truth"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="world", name="cell"), rrb.Vertical(*plots),
                                        column_shares=[3, 1]),
                         rrb.TimePanel(timeline="action", state="collapsed"), collapse_panels=True)


def no_display() -> str | None:
    """Why a native viewer cannot open here (a Linux machine with neither DISPLAY nor
    WAYLAND_DISPLAY: winit would fail in the spawned viewer, and the stream then times out), or
    None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display here (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def open_recording_stream(name: str, save: str | None = None, spawn: bool = False, connect: str | None = None,
                          serve: bool = False):
    """A Rerun RecordingStream writing to an .rrd file, a spawned viewer (the callers check
    no_display first), a viewer at `connect` (rerun+http://HOST:PORT/proxy), or, with `serve`,
    kept in memory until serve_web_viewer gives it its server."""
    import rerun as rr

    rec = rr.RecordingStream("selfcal", recording_id=name)
    rec.send_recording_name(name)  # the viewer's source list shows it, not "<unknown>"
    if save:
        rec.save(save)
    elif spawn:
        rec.spawn()
    elif connect:
        rec.connect_grpc(connect)
    elif not serve:
        raise ValueError("rerun: give a file to save to, spawn, serve, or an address to connect to")
    return rec


def serve_web_viewer(rec, web_port: int) -> str:
    """Serve `rec` (opened with serve=True) and the web viewer on `web_port` that shows it; the
    URL to open on this machine. Both servers live as long as this process; they listen on every
    interface (Rerun's servers have no bind address)."""
    import rerun as rr

    # once: a second serve_grpc starts a second, empty server (rerun 0.46)
    uri = rec.serve_grpc()
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    return f"http://127.0.0.1:{web_port}/?url={uri}"


class RunView:
    """Logs one run into a Rerun RecordingStream, an action at a time."""

    def __init__(self, rec, robot, env=None, T_world_base_true: np.ndarray | None = None):
        import rerun as rr

        self.rr, self.rec, self.robot = rr, rec, robot
        self.T_true = None if T_world_base_true is None else np.asarray(T_world_base_true, dtype=np.float64)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if env is not None:
            m = env.mesh
            rec.log("world/environment", rr.Mesh3D(vertex_positions=m.vertices, triangle_indices=m.faces,
                                                    vertex_normals=m.vertex_normals, albedo_factor=[0.6, 0.45, 0.3]),
                    static=True)
        self.roots = ("world/estimate", "world/truth") if self.T_true is not None else ("world/estimate",)
        for root in self.roots:
            for _, name, mesh in robot.link_meshes:
                rec.log(f"{root}/robot/{name}", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                                                          vertex_normals=mesh.vertex_normals,
                                                          albedo_factor=ARM_ALBEDO[root]), static=True)
        if self.T_true is not None:
            rec.log("world/truth", rr.Transform3D(translation=self.T_true[:3],
                                                  quaternion=rr.Quaternion(xyzw=self.T_true[3:])), static=True)
            rec.log("world/truth", rr.TransformAxes3D(0.2), static=True)
        rec.send_blueprint(run_blueprint(self.T_true is not None))

    def links(self, T_base_link: dict[str, np.ndarray]) -> None:
        """The links' poses (link name -> (7,) in the base frame), at both bases, at the time set."""
        for root in self.roots:
            for name, T in T_base_link.items():
                self._transform(f"{root}/robot/{name}", T)

    def _transform(self, path: str, T: np.ndarray) -> None:
        rr = self.rr
        self.rec.log(path, rr.Transform3D(translation=T[:3], quaternion=rr.Quaternion(xyzw=T[3:])))

    def candidates(self, fields: dict[str, np.ndarray]) -> None:
        """world/candidates from planner/candidates' fields (scene.CANDIDATE_STATES)."""
        weighed = fields["state"] >= 1
        p = np.stack([fields[a][weighed] for a in "xyz"], axis=1)
        state = fields["state"][weighed]
        colors = score_colors(fields["score"][weighed])
        colors[state == 2], colors[state == 3], colors[state == 4] = INFEASIBLE, CHOSEN, FEASIBLE
        self.rec.log("world/candidates", self.rr.Points3D(p, colors=colors, radii=np.where(state == 3, 0.012, 0.005)))

    def prior(self, T_world_base: np.ndarray) -> None:
        """The initial guess, at action 0."""
        self.rec.set_time("action", sequence=0)
        self._transform("world/estimate", np.asarray(T_world_base, dtype=np.float64))
        self.rec.log("world/estimate", self.rr.TransformAxes3D(0.2), static=True)

    def action(self, k: int, t_ns: int | None, command: pb.SlideCommand | None, events: pb.ContactEvents | None,
               estimate: pb.Estimate, verdict: pb.Verdict | None, particles=None,
               T_plan: np.ndarray | None = None, contacts=None, candidates=None) -> None:
        """Everything of action k (messages as on the wire; particles: (K, 3) world positions;
        contacts: the estimator's PointCloud of every event so far, for the residuals;
        candidates: the planner's PointCloud of the touches it weighed)."""
        rr, rec, robot = self.rr, self.rec, self.robot
        rec.set_time("action", sequence=k)
        if t_ns is not None:
            rec.set_time("time", timestamp=np.datetime64(int(t_ns), "ns"))
        T = codec.decode_pose(estimate.T_world_base)
        self._transform("world/estimate", T)
        if T_plan is not None and command is not None:
            self._transform("world/plan", np.asarray(T_plan, dtype=np.float64))
            r, n, d = (np.asarray(v, dtype=np.float64) for v in (command.r_base, command.n_base, command.slide_base))
            rec.log("world/plan/reference", rr.Arrows3D(
                origins=[r + command.standoff * n], vectors=[-command.standoff * n], colors=[(255, 200, 0)],
                labels=[f"action {k}"]))
            rec.log("world/plan/slide", rr.Arrows3D(origins=[r], vectors=[command.max_slide * d],
                                                    colors=[(0, 160, 255)]))
        if candidates is not None:
            self.candidates(codec.cloud_fields(candidates))
        if events is not None and len(events.events):
            q = np.stack([np.asarray(e.q, dtype=np.float64) for e in events.events])
            c = np.array([e.contact for e in events.events], dtype=bool)
            R, p = zip(*(robot.fk_rotation_translation(qj) for qj in q))
            tips = np.stack([pj + Rj @ robot.tip_ee for Rj, pj in zip(R, p)])
            colors = np.where(c[:, None], np.array(RED)[None], np.array(GREEN)[None]).astype(np.uint8)
            if contacts is not None:  # the estimator's residuals of this action's events, at its estimate
                fields = codec.cloud_fields(contacts)
                mine = fields["action"] == k
                if mine.sum() == len(c):
                    colors[c] = residual_colors(1e-3 * fields["residual_mm"][mine][c])
            for root in self.roots:
                rec.log(f"{root}/contacts", rr.Points3D(tips, colors=colors, radii=0.004))
            self.links({name: T for (_, name, _), T in zip(robot.link_meshes, robot.link_poses(q[-1]))})
        if particles is not None:
            rec.log("world/particles", rr.Points3D(np.asarray(particles), colors=[(120, 120, 255)], radii=0.002))
        if self.T_true is not None:
            e_t, e_r = np.linalg.norm(T[:3] - self.T_true[:3]), se3.geodesic_angle(T[3:], self.T_true[3:])
            rec.log("plots/error/translation_cm", rr.Scalars(100.0 * float(e_t)))
            rec.log("plots/error/rotation_rad", rr.Scalars(float(e_r)))
        if verdict is not None:
            rec.log("plots/sigma_scale", rr.Scalars(verdict.sigma_scale))
            for name in ("confident", "stable", "consistent"):
                rec.log(f"plots/criteria/{name}", rr.Scalars(float(getattr(verdict, name))))
        if events is not None:
            rec.log("plots/contacts", rr.Scalars(float(sum(e.contact for e in events.events))))


def view_recording(recording, rec, robot=None) -> int:
    """Log a recorded run (replay.Recording) into `rec`; returns the number of actions shown."""
    from selfcal_core.config import from_dict
    from selfcal_core.robot import RobotModel
    from selfcal_core.scene import load_scene

    config = from_dict(recording.config)
    robot = robot or RobotModel.load(config.robot)
    env = load_scene(recording.info.object).env
    view = RunView(rec, robot, env, recording.T_world_base_true)
    T_prev = codec.decode_pose(recording.info.T_world_base_guess)
    view.prior(T_prev)
    clouds, contacts, candidates, times, order = {}, {}, {}, {}, {}
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    for name, t_ns, payload in recording.messages:
        if name == "estimator/estimate":
            a = pb.Estimate.FromString(payload).action
            times.setdefault(a, t_ns)
            order[t_ns] = a
        elif name in ("estimator/particles", "estimator/contacts"):
            # a cloud follows its action's Estimate: it belongs to the latest one before it
            last = max((t for t in order if t <= t_ns), default=None)
            if last is not None:
                (clouds if name == "estimator/particles" else contacts).setdefault(order[last], payload)
        elif name == "planner/candidates":
            cloud = PointCloud.FromString(payload)
            action = codec.cloud_fields(cloud)["action"]
            if len(action):
                candidates[int(action[0])] = cloud
        elif name == "robot/links":  # the arm as it moved, on the time timeline alone
            rec.reset_time()
            rec.set_time("time", timestamp=np.datetime64(int(t_ns), "ns"))
            view.links({tf.child_frame_id: np.array([tf.translation.x, tf.translation.y, tf.translation.z,
                                                     tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
                        for tf in FrameTransforms.FromString(payload).transforms})
    rec.reset_time()
    shown = 0
    for k in sorted(a for a in recording.estimates if a > 0):
        cloud = codec.decode_point_cloud(PointCloud.FromString(clouds[k])) if k in clouds else None
        view.action(k, times.get(k), recording.commands.get(k), recording.events.get(k), recording.estimates[k],
                    recording.verdicts.get(k), cloud, T_prev,
                    PointCloud.FromString(contacts[k]) if k in contacts else None,
                    candidates.get(k))
        T_prev = codec.decode_pose(recording.estimates[k].T_world_base)
        shown += 1
    return shown
