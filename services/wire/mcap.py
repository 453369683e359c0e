"""MCAP, the recordings' format: `McapLog` writes one run's file (the exact payload bytes that
crossed the wire, protobuf encoding with the schemas embedded, zstd chunks, full index, CRCs;
the run's RunInfo as metadata and its config as an attachment), `RunRecorder` writes an
in-process run as the services would have, and `read_recording` decodes a file for replay,
report and view. Chunks are small and flushed as they fill, so a killed writer leaves a file
readable up to its last complete chunk."""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import time

import numpy as np
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from selfcal_core.calibrate import event_poses
from selfcal_core.validate import Validation

from . import codec, scene, topics
from .proto import selfcal_v1_pb2 as pb

__all__ = ["CHUNK_BYTES", "FLUSH_PERIOD", "McapLog", "Recording", "RunRecorder", "file_descriptor_set", "read_recording"]

FLUSH_PERIOD = 1.0  # s: the longest a message waits in memory before it is in the file
CHUNK_BYTES = 64 * 1024  # what a kill may lose at most (about 0.1 s of robot state)


def file_descriptor_set(message_class) -> bytes:
    """The message's .proto file and all it imports, dependencies first (MCAP's protobuf schema)."""
    fds, seen = FileDescriptorSet(), set()

    def add(fd):
        if fd.name not in seen:
            seen.add(fd.name)
            for dep in fd.dependencies:
                add(dep)
            fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


class McapLog:
    """One run's MCAP file: `write(topic, payload, t_ns)` per message, then `close()`."""

    def __init__(self, path: str):
        from mcap.writer import CompressionType, Writer

        self._f = open(path, "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True)
        self._w.start(profile="", library="selfcal")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._flushed = time.monotonic()

    def _channel(self, topic: topics.Topic) -> int:
        if topic.name not in self._channels:
            name = topic.message.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(name, "protobuf", file_descriptor_set(topic.message))
            self._channels[topic.name] = self._w.register_channel(
                topics.recorded(topic.name), "protobuf", self._schemas[name])
        return self._channels[topic.name]

    def write(self, topic: topics.Topic, payload: bytes, t_ns: int) -> None:
        """Append one message; the chunk under way is closed and written out once FLUSH_PERIOD
        has passed since the last, so that a killed writer loses at most that much."""
        self._w.add_message(self._channel(topic), log_time=t_ns, data=payload, publish_time=t_ns,
                            sequence=self.counts.get(topic.name, 0))
        self.counts[topic.name] = self.counts.get(topic.name, 0) + 1
        if topic.message is pb.RunInfo:
            info = pb.RunInfo.FromString(payload)
            self._w.add_metadata("run_info", {"run_id": info.run_id, "seed": str(info.seed), "object": info.object,
                                              "git_revision": info.git_revision,
                                              "service_versions": json.dumps(dict(info.service_versions))})
            self._w.add_attachment(t_ns, t_ns, "config.json", "application/json", info.config_json.encode())
        now = time.monotonic()
        if now - self._flushed > FLUSH_PERIOD:
            self._w.flush()
            self._flushed = now

    def close(self) -> None:
        self._w.finish()
        self._f.close()


class RunRecorder:
    """`selfcal calibrate`'s run.mcap: per action the messages the services would have sent
    (the scene at the start; command, events, Estimate, the viewers' messages, Verdict, the
    driver's DONE status), built by the services' own functions, so that `selfcal replay`
    reproduces it as it reproduces a pipeline's recording. Use as run_calibration's observer;
    `close(result)` ends the file with the RunResult."""

    def __init__(self, path: str, spec, setup):
        self.spec, self.config, self.setup = spec, spec.calibration_config, setup
        self.log = McapLog(path)
        t = time.time()
        self._write({"run/info": spec.run_info(), "run/scene": scene.run_scene(setup.env, setup.robot, t)})
        if spec.truth is not None:
            self._write({"run/truth": scene.truth_transform(spec.truth, t)})
        self.rng = np.random.default_rng(spec.seed)  # the estimator service's cloud decimation
        self.contacts = scene.ContactHistory(setup.robot.tip_ee)
        self.T_plan = np.array(spec.T_world_base_guess)  # the estimate the next action is planned from

    def _write(self, msgs: dict) -> None:
        for name, msg in msgs.items():
            self.log.write(topics.TOPICS[name], msg.SerializeToString(), time.time_ns())

    def __call__(self, rec, cmd, events, estimator, update, choice, driver_stats: dict | None = None) -> dict:
        """Writes the action's messages; returns them by topic name. driver_stats: the driver's
        `stats()` after the action, for its DONE status (as the driver service sends it)."""
        now = time.time()
        G = event_poses(self.setup.robot, events)
        self.contacts.add(rec.action, G, events.contact)
        msgs = {
            "planner/candidates": scene.candidate_cloud(self.setup.candidates.r, choice, now),
            "planner/plan": scene.plan_scene(cmd, self.T_plan, now),
            "driver/command": codec.encode_command(cmd, rec.candidate),
            "contact/events": codec.encode_events(events),
            "estimator/estimate": codec.encode_update(update, self.config),
            "estimator/tf": codec.frame_transform(update.result.estimate, now),
            "estimator/particles": codec.cloud_message(estimator.pf.particles_numpy(), self.rng, now),
            "estimator/contacts": self.contacts.cloud(self.setup.model, update.result.estimate, now),
            "verifier/verdict": codec.encode_verdict(rec.action, rec.verdict),
        }
        if driver_stats is not None:  # (the samples: none streamed in process)
            msgs["driver/status"] = codec.action_end(rec.action, events.outcome, 0, driver_stats)
        if events.count:  # the arm at the action's last observation (no stream in process)
            msgs["robot/links"] = scene.link_transforms(self.setup.robot, events.q[-1], now)
        self._write(msgs)
        self.T_plan = update.best
        return msgs

    def close(self, result: dict | None) -> None:
        """result: the run's result.json, or None for a run cut short (no RunResult)."""
        if result is not None:
            est = np.array(result["estimate"]["xyz"] + result["estimate"]["quat_xyzw"])
            msg = pb.RunResult(run_id=self.spec.run_id, converged=result["converged"],
                               stop_reason=result["stop_reason"], actions=result["actions"],
                               T_world_base=codec.encode_pose(est))
            if result.get("validation") is not None:
                codec.encode_validation(msg, Validation.from_json(result["validation"]))
            self.log.write(topics.TOPICS["run/result"], msg.SerializeToString(), time.time_ns())
        self.log.close()


@dataclasses.dataclass
class Recording:
    """What a run's MCAP holds, decoded. messages: (topic, log time ns, payload bytes) of every
    message, in log-time order (for republishing)."""

    path: str
    info: pb.RunInfo
    events: dict[int, pb.ContactEvents]
    commands: dict[int, pb.SlideCommand]
    estimates: dict[int, pb.Estimate]
    verdicts: dict[int, pb.Verdict]
    result: pb.RunResult | None
    messages: list[tuple[str, int, bytes]]
    notes: list[str] = dataclasses.field(default_factory=list)  # what could not be read, if anything

    @property
    def config(self) -> dict:
        return json.loads(self.info.config_json)

    @property
    def T_world_base_true(self) -> np.ndarray | None:
        return codec.decode_pose(self.info.T_world_base_true) if self.info.HasField("T_world_base_true") else None


MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_SIZE_LIMIT = 256 * 2**20  # bytes: a longer record is a corrupt length field, not data


def read_recording(path: str) -> Recording:
    """Decode a selfcal MCAP, CRCs checked, record after record: a file cut short (its writer
    killed) is read up to its last complete chunk, and a message that does not decode as its
    topic's type is skipped; `notes` says what was lost. Raises ValueError naming the file when
    nothing of a selfcal run can be read from it."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    from google.protobuf.message import DecodeError

    if os.path.isdir(path):
        raise ValueError(f"{path}: a directory, not a recording (run.mcap)")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ValueError(f"{path}: not a readable MCAP file (it does not begin with MCAP's magic bytes)")
    channels: dict[int, str] = {}
    by_topic: dict[str, dict[int, object]] = {}
    info, result, messages, notes, skipped = None, None, [], [], {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.recorded_topic(channels.get(record.channel_id, ""))
                    if topic is not None:
                        messages.append((topic, record.log_time, record.data))
        except (McapError, EOFError, OSError, ValueError, struct.error) as exc:
            if not messages:
                raise ValueError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
            notes.append(f"the file ({size} bytes) breaks off inside a record ({type(exc).__name__}): "
                         f"{len(messages)} messages recovered up to there, the rest is lost")
    messages.sort(key=lambda m: m[1])  # log-time order (chunks are written as they fill)
    kept = []
    for topic, t_ns, data in messages:
        try:
            msg = topic.message.FromString(data)
        except DecodeError:
            skipped[topic.name] = skipped.get(topic.name, 0) + 1
            continue
        kept.append((topic.name, t_ns, data))
        if topic.name == "run/info":
            info = info or msg
        elif topic.name == "run/result":
            result = msg
        elif topic.name in ("contact/events", "driver/command", "estimator/estimate", "verifier/verdict"):
            by_topic.setdefault(topic.name, {}).setdefault(msg.action, msg)  # the first of each action
    if skipped:
        notes.append("skipped messages that do not decode: " + ", ".join(f"{n} on {t}" for t, n in skipped.items()))
    if info is None:
        raise ValueError(f"{path}: no run/info message: not a selfcal run")
    return Recording(path, info, by_topic.get("contact/events", {}), by_topic.get("driver/command", {}),
                     by_topic.get("estimator/estimate", {}), by_topic.get("verifier/verdict", {}), result, kept, notes)
