"""Regenerate selfcal_v1_pb2.py from selfcal_v1.proto: `python -m services.wire.proto.generate`
(needs grpcio-tools, a test dependency)."""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO = "selfcal_v1.proto"


def protoc(*args: str) -> None:
    import grpc_tools
    from grpc_tools import protoc as _protoc

    include = os.path.join(os.path.dirname(grpc_tools.__file__), "_proto")  # google/protobuf/*.proto
    rc = _protoc.main(["protoc", f"-I{HERE}", f"-I{include}", *args, os.path.join(HERE, PROTO)])
    if rc != 0:
        raise RuntimeError(f"protoc failed on {PROTO} (exit {rc})")


if __name__ == "__main__":
    protoc(f"--python_out={HERE}")
    print(f"wrote {os.path.join(HERE, 'selfcal_v1_pb2.py')}", file=sys.stderr)
