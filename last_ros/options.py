"""Config dataclasses whose fields carry their help, and the command-line options derived from them:
one place declares a setting, its default and its help, and every field is reachable from the CLI."""

from __future__ import annotations

import argparse
import dataclasses


def option(default, text: str, **meta):
    """A config field with its help text (and `choices`, or `item` for a list's element type)."""
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"help": text, **meta})
    return dataclasses.field(default=default, metadata={"help": text, **meta})


def add_dataclass_options(ap: argparse.ArgumentParser, cls, skip=(), flags: dict | None = None) -> None:
    """An option per field of `cls` (`--field-name`, or the name `flags` gives), typed by its default:
    bool fields are switches, list fields take comma-separated values."""
    flags = flags or {}
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = getattr(defaults, f.name)
        flag = flags.get(f.name, "--" + f.name.replace("_", "-"))
        text = f.metadata.get("help", "")
        if isinstance(default, bool):
            ap.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=text)
        elif isinstance(default, list):
            kind = f.metadata.get("item", str)
            ap.add_argument(flag, dest=f.name, default=default, metavar="A,B,...",
                            type=lambda text, kind=kind: [kind(x) for x in text.split(",") if x.strip()],
                            help=f"{text} (default: {','.join(map(str, default)) or 'none'})")
        else:
            ap.add_argument(flag, dest=f.name, type=type(default), default=default,
                            choices=f.metadata.get("choices"), help=f"{text} (default: {default})")


def dataclass_from_args(cls, args, **extra):
    """An instance of `cls` from the parsed options (and `extra` fields given otherwise)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{**{k: v for k, v in vars(args).items() if k in names}, **extra})
