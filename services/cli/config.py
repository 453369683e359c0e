"""`selfcal config show [--config FILE] [--set K=V ...]`: every configuration key with its
value, and the reason for its default as config.py states it."""

from __future__ import annotations

import dataclasses
import io
import tokenize

from ..wire.runspec import UsageError
from .common import parse_set

__all__ = ["add_parser", "field_notes", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("config", help="show the configuration: every key, its value and why")
    c = p.add_subparsers(dest="config_command", required=True)
    s = c.add_parser("show", help="every key with its effective value, unit and reason (from config.py)")
    s.add_argument("--config", help="a TOML file to apply first")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="any config key, e.g. filter.sigma_p=0.004")


def field_notes() -> dict[str, str]:
    """'section.key' -> the comment on (or right above) its line in selfcal_core/config.py."""
    import inspect

    from selfcal_core import config

    notes, section, above = {}, "", []
    lines = inspect.getsource(config).splitlines()
    comments = {t.start[0]: t.string.lstrip("# ").strip()
                for t in tokenize.generate_tokens(io.StringIO("\n".join(lines) + "\n").readline)
                if t.type == tokenize.COMMENT}
    for i, line in enumerate(lines, 1):
        stripped = line.strip()
        if line.startswith("class "):  # the top-level config has no section line
            section, above = "", []
        elif stripped.startswith('section = "'):
            section, above = stripped.split('"')[1], []
        elif stripped.startswith("#"):
            above.append(comments.get(i, ""))
            continue
        elif line.startswith("    ") and not line.startswith("     ") and ":" in stripped and "=" in stripped \
                and not stripped.startswith(("def ", "return", "_check", "object.")):
            name = stripped.split(":")[0].strip()
            if name.isidentifier():
                note = comments.get(i) or " ".join(above)
                notes[f"{section}.{name}" if section else name] = note
        if not stripped.startswith("#"):
            above = []
    return notes


def run(args) -> int:
    from selfcal_core.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, parse_set(args.set))
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    notes = field_notes()

    def rows(obj, prefix):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(value):
                yield from rows(value, f"{key}.")
            else:
                shown = dict(value) if hasattr(value, "items") else value
                yield key, shown, notes.get(key, "")

    for key, value, note in rows(cfg, ""):
        print(f"{key} = {value!r}" + (f"  # {note}" if note else ""))
    return 0
