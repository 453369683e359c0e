"""The Zenoh session of any selfcal process: a zenoh.Config from the command line's flags (the
zenoh-python examples' style: --mode, --connect, --listen, --zenoh-config, --zenoh-credentials)."""

from __future__ import annotations

import json
import os

__all__ = ["credentials", "zenoh_config"]


# the config's file paths, resolved against the config file's folder when relative (zenoh would
# take them relative to wherever the service happens to be started)
_PATH_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
              "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
              "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file")


def credentials(path: str, user: str) -> str:
    """The password of `user` in a `user:password` file."""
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
