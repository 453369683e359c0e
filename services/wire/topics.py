"""Every Zenoh key of the pipeline, its payload type and how it is sent.

Keys are `selfcal/<run id>/<topic>`; liveliness tokens `selfcal/<run id>/alive/<service>`. A
recording names its channels `/selfcal/<topic>` (`recorded`), the same in every run, so that a
saved Foxglove layout or Rerun blueprint opens the next run too; the run id is in its metadata.
Commands, observations and the 1 kHz robot state (the observation is made of its samples) go
reliable with blocking congestion control (never lost: a slow subscriber slows the simulated
arm instead, and what a broken link lost comes back from the publisher's cache: `node.Node`); the
visualization topics may be dropped under load (zenoh's DROP drops the newest
sample when its queue is full). The viewers' topics are Foxglove's well-known schemas
(`scene.py` builds them)."""

from __future__ import annotations

from dataclasses import dataclass

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from .proto import selfcal_v1_pb2 as pb

__all__ = ["PREFIX", "SERVICES", "TOPICS", "Topic", "alive_key", "key", "recorded", "recorded_topic", "run_prefix",
           "topic_of_key"]

PREFIX = "selfcal"

# the processes of one run, in the order `selfcal launch` starts them
SERVICES = ("recorder", "driver", "contact", "estimator", "verifier", "planner")


@dataclass(frozen=True)
class Topic:
    name: str
    message: type  # protobuf message class
    reliable: bool  # reliable + blocking, else best effort + drop
    publisher: str  # the service that publishes it


TOPICS = {
    t.name: t
    for t in [
        Topic("run/info", pb.RunInfo, True, "planner"),
        Topic("run/result", pb.RunResult, True, "planner"),
        Topic("run/scene", SceneUpdate, True, "planner"),  # the environment and the links' meshes, once
        Topic("run/truth", FrameTransform, True, "planner"),  # world -> base_truth, once, in simulation
        Topic("robot/state", pb.RobotStateBatch, True, "driver"),  # every sample: the observation is made of them
        Topic("robot/links", FrameTransforms, False, "driver"),  # base_estimate -> each link, 10 Hz
        Topic("driver/command", pb.SlideCommand, True, "planner"),
        Topic("planner/plan", SceneUpdate, False, "planner"),  # the command drawn in the world
        Topic("planner/candidates", PointCloud, False, "planner"),  # the touches weighed for it
        Topic("driver/status", pb.ActionStatus, True, "driver"),
        Topic("driver/events", pb.ContactEvents, True, "driver"),  # drivers that detect contact themselves
        Topic("contact/events", pb.ContactEvents, True, "contact"),
        Topic("contact/checks", pb.ContactEvents, True, "contact"),  # of validation touches: not for the filter
        Topic("estimator/estimate", pb.Estimate, True, "estimator"),
        Topic("estimator/tf", FrameTransform, False, "estimator"),
        Topic("estimator/particles", PointCloud, False, "estimator"),
        Topic("estimator/contacts", PointCloud, False, "estimator"),  # every event so far at the estimate
        Topic("verifier/verdict", pb.Verdict, True, "verifier"),
    ]
}


def run_prefix(run_id: str) -> str:
    if not run_id or any(c in run_id for c in "/*$?#"):
        raise ValueError(f"run id {run_id!r}: expected a non-empty name without / * $ ? #")
    return f"{PREFIX}/{run_id}"


def key(run_id: str, topic: str) -> str:
    if topic not in TOPICS:
        raise KeyError(f"unknown topic {topic!r}: expected one of {', '.join(TOPICS)}")
    return f"{run_prefix(run_id)}/{topic}"


def alive_key(run_id: str, service: str) -> str:
    return f"{run_prefix(run_id)}/alive/{service}"


def topic_of_key(run_id: str, key_expr: str) -> Topic | None:
    """The topic a received key belongs to, or None (another run's, a liveliness token)."""
    head = run_prefix(run_id) + "/"
    return TOPICS.get(key_expr[len(head):]) if key_expr.startswith(head) else None


def recorded(topic: str) -> str:
    """The channel a recording keeps the topic's messages on."""
    if topic not in TOPICS:
        raise KeyError(f"unknown topic {topic!r}: expected one of {', '.join(TOPICS)}")
    return f"/{PREFIX}/{topic}"


def recorded_topic(channel: str) -> Topic | None:
    """The topic of a recording's channel, or None (not a selfcal topic). Recordings made before
    the channels were named `/selfcal/<topic>` named them by key, `selfcal/<run id>/<topic>`."""
    parts = channel.split("/", 2)
    if channel.startswith("/"):
        parts = channel[1:].split("/", 1)
        return TOPICS.get(parts[1]) if len(parts) == 2 and parts[0] == PREFIX else None
    return TOPICS.get(parts[2]) if len(parts) == 3 and parts[0] == PREFIX else None
