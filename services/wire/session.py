"""The Zenoh session of any selfcal process: a zenoh.Config from the command line's flags (the
zenoh-python examples' style: --mode, --connect, --listen, --zenoh-config, --zenoh-credentials),
and the run key that authenticates every message of a run (`mac`, in the sample's attachment:
the payload stays the plain protobuf that MCAP, Foxglove and Rerun read)."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat

__all__ = ["credentials", "load_run_key", "mac", "make_run_key", "private", "zenoh_config"]

RUN_KEY_BYTES = 32


def make_run_key(path: str) -> bytes:
    """A new random run key in `path`, readable by its owner only (mode 0600)."""
    key = secrets.token_bytes(RUN_KEY_BYTES)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


def load_run_key(path: str) -> bytes:
    """The run key in `path` (hex); refused if others may read it or it is not one."""
    private(path, "--run-key")
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError as exc:
        raise ValueError(f"--run-key {path}: {exc.strerror}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != RUN_KEY_BYTES:
        raise ValueError(f"--run-key {path}: expected {RUN_KEY_BYTES} bytes in hex (as `selfcal launch` writes it)")
    return key


def mac(key: bytes, run_id: str, key_expr: str, payload: bytes) -> bytes:
    """HMAC-SHA256 of a message: its bytes, the key it is put on and the run it belongs to."""
    return hmac.new(key, b"\0".join((run_id.encode(), key_expr.encode(), payload)), hashlib.sha256).digest()


# the config's file paths, resolved against the config file's folder when relative (zenoh would
# take them relative to wherever the service happens to be started)
_PATH_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
              "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
              "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file")


def private(path: str, what: str) -> None:
    """Refuse a secret file (passwords, a key) that others than its owner may read."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise ValueError(f"{what} {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"{what} {path}: readable by others (mode {stat.S_IMODE(mode):o}): chmod 600 it")


def credentials(path: str, user: str) -> str:
    """The password of `user` in a `user:password` file (mode 0600)."""
    private(path, "--zenoh-credentials")
    try:
        with open(path) as f:
            lines = [ln.strip() for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as exc:
        raise ValueError(f"--zenoh-credentials {path}: {exc.strerror}") from None
    for ln in lines:
        name, sep, password = ln.partition(":")
        if not sep:
            raise ValueError(f"--zenoh-credentials {path}: line {ln!r} is not user:password")
        if name == user:
            return password
    raise ValueError(f"--zenoh-credentials {path}: no line for user {user!r}")


def zenoh_config(args, user: str | None = None) -> "zenoh.Config":  # noqa: F821
    """A zenoh.Config from the flags. Without any, an isolated peer: no multicast scouting, listening
    on a free loopback port (peers of one machine find each other through --connect). With
    --zenoh-credentials, `user` (the service's name) authenticates with its password there."""
    import zenoh

    if getattr(args, "zenoh_config", None):
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
        except Exception as exc:  # zenoh raises its own ZError with the parser's message
            # (zenoh's message ends with the place in its Rust source: not the user's concern)
            raise ValueError(f"--zenoh-config {args.zenoh_config}: {str(exc).split(' at /')[0]}") from None
        folder = os.path.dirname(os.path.abspath(args.zenoh_config))
        for k in _PATH_KEYS:
            value = json.loads(conf.get_json(k))
            if isinstance(value, str) and value and not os.path.isabs(value):
                value = os.path.join(folder, value)
                if not os.path.isfile(value):
                    raise ValueError(f"--zenoh-config {args.zenoh_config}: {k} {value} does not exist")
                conf.insert_json5(k, json.dumps(value))
            if isinstance(value, str) and value and k.endswith(("dictionary_file", "private_key")):
                private(value, f"--zenoh-config {args.zenoh_config}: {k}")
    else:
        conf = zenoh.Config()
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if getattr(args, "mode", None):
        conf.insert_json5("mode", json.dumps(args.mode))
    if getattr(args, "connect", None):
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if getattr(args, "listen", None):
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if not getattr(args, "multicast_scouting", False):
        conf.insert_json5("scouting/multicast/enabled", "false")
    if getattr(args, "zenoh_credentials", None) and user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(credentials(args.zenoh_credentials, user)))
    return conf
