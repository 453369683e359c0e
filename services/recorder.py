"""`selfcal service recorder`: every message of the run, exactly the bytes that crossed the wire,
into one MCAP file (protobuf encoding with the schemas embedded, zstd chunks, full index, CRCs);
the run's RunInfo as metadata and its config as an attachment. Chunks are small and flushed as
they fill, so a killed recorder leaves a file readable up to its last complete chunk."""

from __future__ import annotations

import json
import logging
import os
import queue
import time

import numpy as np
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from . import topics
from .proto import selfcal_v1_pb2 as pb

__all__ = ["McapLog", "RunRecorder", "file_descriptor_set", "run"]

log = logging.getLogger(__name__)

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

    def __init__(self, path: str, run_id: str):
        from mcap.writer import CompressionType, Writer

        self.run_id = run_id
        self._f = open(path, "wb")
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD, enable_crcs=True,
                         enable_data_crcs=True)
        self._w.start(profile="", library="selfcal")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def _channel(self, topic: topics.Topic) -> int:
        if topic.name not in self._channels:
            name = topic.message.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = self._w.register_schema(name, "protobuf", file_descriptor_set(topic.message))
            self._channels[topic.name] = self._w.register_channel(
                topics.key(self.run_id, topic.name), "protobuf", self._schemas[name])
        return self._channels[topic.name]

    def write(self, topic: topics.Topic, payload: bytes, t_ns: int) -> None:
        self._w.add_message(self._channel(topic), log_time=t_ns, data=payload, publish_time=t_ns,
                            sequence=self.counts.get(topic.name, 0))
        self.counts[topic.name] = self.counts.get(topic.name, 0) + 1
        if topic.message is pb.RunInfo:
            info = pb.RunInfo.FromString(payload)
            self._w.add_metadata("run_info", {"run_id": info.run_id, "seed": str(info.seed), "object": info.object,
                                              "git_revision": info.git_revision,
                                              "service_versions": json.dumps(dict(info.service_versions))})
            self._w.add_attachment(t_ns, t_ns, "config.json", "application/json", info.config_json.encode())

    def close(self) -> None:
        self._w.finish()
        self._f.close()


class RunRecorder:
    """`selfcal calibrate`'s run.mcap: per action the messages the services would have sent
    (command, events, Estimate, tf, particle cloud, Verdict), built by the services' own
    functions, so that `selfcal replay` reproduces it as it reproduces a pipeline's recording.
    Use as run_calibration's observer; `close(result)` ends the file with the RunResult."""

    def __init__(self, path: str, spec):
        self.spec, self.config = spec, spec.calibration_config
        self.log = McapLog(path, spec.run_id)
        self.log.write(topics.TOPICS["run/info"], spec.run_info().SerializeToString(), time.time_ns())
        self.rng = np.random.default_rng(spec.seed)  # the estimator service's cloud decimation

    def __call__(self, rec, cmd, events, estimator, update) -> dict:
        """Writes the action's messages; returns them by topic name."""
        from . import codec
        from .estimator import cloud_message, estimate_message

        u = update
        now = time.time()
        msgs = {
            "driver/command": codec.encode_command(cmd, rec.candidate),
            "contact/events": codec.encode_events(events),
            "estimator/estimate": estimate_message(rec.action, u.result, u.consistency_distance,
                                                   u.consistency_contact, self.config, u.sigma_scale,
                                                   u.update_time_s),
            "estimator/tf": codec.frame_transform(u.result.estimate, now),
            "estimator/particles": cloud_message(estimator, self.rng, now),
            "verifier/verdict": codec.encode_verdict(rec.action, rec.verdict),
        }
        for name, msg in msgs.items():
            self.log.write(topics.TOPICS[name], msg.SerializeToString(), time.time_ns())
        return msgs

    def close(self, result: dict | None) -> None:
        """result: the run's result.json, or None for a run cut short (no RunResult)."""
        from . import codec

        if result is not None:
            est = np.array(result["estimate"]["xyz"] + result["estimate"]["quat_xyzw"])
            msg = pb.RunResult(run_id=self.spec.run_id, converged=result["converged"],
                               stop_reason=result["stop_reason"], actions=result["actions"],
                               T_world_base=codec.encode_pose(est))
            self.log.write(topics.TOPICS["run/result"], msg.SerializeToString(), time.time_ns())
        self.log.close()


def run(node, spec) -> int:
    os.makedirs(spec.out, exist_ok=True)
    path = os.path.join(spec.out, "run.mcap")
    mlog = McapLog(path, spec.run_id)
    samples: queue.Queue = queue.Queue()

    def on_sample(sample):
        samples.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    node.subscribe_raw(topics.run_prefix(spec.run_id) + "/**", on_sample)
    log.info("recorder: writing %s", path)
    try:
        while True:
            try:
                k, payload, t_ns = samples.get(timeout=0.2)
            except queue.Empty:
                if node.stopped.is_set():
                    break
                continue
            topic = topics.topic_of_key(spec.run_id, k)
            if topic is None:
                continue  # liveliness tokens and queries are not messages
            mlog.write(topic, payload, t_ns)
    finally:
        mlog.close()
        log.info("recorder: %s closed: %s", path, ", ".join(f"{k} {v}" for k, v in sorted(mlog.counts.items())))
    return 0
