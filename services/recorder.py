"""`selfcal service recorder`: every message of the run, exactly the bytes that crossed the wire,
into one MCAP file (`wire.mcap.McapLog`: protobuf encoding with the schemas embedded, zstd
chunks, full index, CRCs; the run's RunInfo as metadata and its config as an attachment). Chunks
are small and flushed as they fill, so a killed recorder leaves a file readable up to its last
complete chunk."""

from __future__ import annotations

import logging
import os

from google.protobuf.message import DecodeError

from .wire import topics
from .wire.mcap import McapLog

__all__ = ["run"]

log = logging.getLogger(__name__)


def run(node, spec) -> int:
    os.makedirs(spec.out, exist_ok=True)
    path = os.path.join(spec.out, "run.mcap")
    mlog = McapLog(path)

    def on_sample(sample):
        key, payload, t_ns = sample
        topic = topics.topic_of_key(spec.run_id, key)
        if topic is None:  # liveliness tokens and queries are not messages
            return
        try:  # only what decodes as its topic's type is recorded: replay must not meet garbage
            topic.message.FromString(payload)
        except DecodeError as exc:
            raise ValueError(f"not a {topic.message.DESCRIPTOR.name}: {exc}") from None
        mlog.write(topic, payload, t_ns)

    node.subscribe_raw(topics.run_prefix(spec.run_id) + "/**", on_sample)
    node.ready()
    log.info("recorder: writing %s", path)
    try:
        node.spin()
        node.drain()  # what arrived before the stop
    finally:
        mlog.close()
        log.info("recorder: %s closed: %s", path, ", ".join(f"{k} {v}" for k, v in sorted(mlog.counts.items())))
    return 0
