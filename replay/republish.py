"""`selfcal replay RUN.mcap --republish`: the recorded payloads back onto Zenoh, under the same
keys (or another run id), keeping their relative timing scaled by `rate`, so that a live service
or any subscriber consumes them as if the run were happening."""

from __future__ import annotations

import logging
import time

from services.wire import topics
from services.wire.mcap import Recording

__all__ = ["republish"]

log = logging.getLogger(__name__)


def republish(rec: Recording, zenoh_args, run_id: str | None = None, rate: float = 1.0,
              topics_only: list[str] | None = None, should_stop=lambda: False) -> int:
    """Publish every recorded message (those of `topics_only`, if given) at its recorded time
    offset divided by `rate` (0: as fast as possible). Returns how many were sent."""
    import zenoh

    from services.wire.session import zenoh_config

    if rate < 0:
        raise ValueError(f"--rate {rate}: expected >= 0 (0: as fast as possible)")
    run_id = run_id or rec.info.run_id
    session = zenoh.open(zenoh_config(zenoh_args, "replay"))
    publishers = {}
    sent = 0
    try:
        t_first = rec.messages[0][1] if rec.messages else 0
        t_start = time.monotonic()
        for name, t_ns, payload in rec.messages:
            if topics_only and name not in topics_only:
                continue
            if should_stop():
                break
            if rate > 0:
                delay = (t_ns - t_first) * 1e-9 / rate - (time.monotonic() - t_start)
                if delay > 0:
                    time.sleep(delay)
            if name not in publishers:
                reliable = topics.TOPICS[name].reliable
                publishers[name] = session.declare_publisher(
                    topics.key(run_id, name),
                    congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
                    reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT)
            publishers[name].put(payload)
            sent += 1
    finally:
        for p in publishers.values():
            p.undeclare()
        session.close()
    log.info("republished %d messages of %s as run %s", sent, rec.path, run_id)
    return sent
