"""Config dataclasses whose fields carry their help, the command-line options derived from them, and the
way back (`to_argv`): one place declares a setting, its default, its help and its flag, and a driver that
holds a config can run the command that takes it.

The rule: field `name` is the option `--name` with `_` as `-` (or the field's `flag`); a bool is a switch
(`--name` / `--no-name`); a list takes comma-separated values; a dict field with `keys` (a dataclass) holds
overrides of that dataclass's fields named in `names` ({field: (help, choices or None)}), each its own
option, set only when given. A `positional` field is an argument, not an option (a list: any number of
them, at least one if `required`), and comes first in `to_argv`.

What a command takes that is about how one sitting runs, not what it computes (a progress bar, resuming,
a cache), is a `RunFlags` dataclass of the same kind, kept apart from the config so that it is never
stored with a result, hashed into a cached folder or compared on resume.
"""

from __future__ import annotations

import argparse
import dataclasses


def option(default, text: str, **meta):
    """A config field with its help text, and optionally `choices`, `item` (a list's element type), `flag` (its
    option when not --field-name), `keys` and `names` (a dict of overrides, see above), `positional` (an
    argument; with `required`, a list of at least one, and `metavar`), or `none` ((flag, help): an option
    that sets the field to None, as --no-cache is the none of --cache's folder)."""
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata={"help": text, **meta})
    return dataclasses.field(default=default, metadata={"help": text, **meta})


def flag_of(f: dataclasses.Field) -> str:
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def _overrides(f: dataclasses.Field) -> list[tuple[str, object, str, tuple | None]]:
    """A dict field's overridable settings: (name, default in its dataclass, help, choices)."""
    keys = f.metadata.get("keys")
    return [(n, getattr(keys(), n), *about) for n, about in f.metadata["names"].items()] if keys else []


def _plain(text) -> str:
    """Help text as written: argparse %-formats every help string, so a "%" of ours is doubled."""
    return str(text).replace("%", "%%")


def _boolean(text: str) -> bool:
    """An override's true or false (bool("false") would be True)."""
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}.get(text.strip().lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"{text!r}: expected true or false")
    return value


def _with_default(text: str, shown: str) -> str:
    """The help text and its default, said once: a text that names its own default (what an empty value
    means, "Table 1's") keeps its words, and an empty default is not printed as "(default: )"."""
    return text if "(default" in text or not shown else f"{text} (default: {_plain(shown)})"


def _choices_metavar(choices) -> str | None:
    """{a,b,c} without the empty choice (the empty value means "unset", which the help text says)."""
    return "{" + ",".join(c for c in choices if c != "") + "}" if choices and "" in choices else None


def _list_of(kind):
    """A list option's type: comma-separated `kind`s; argparse names it in a refusal ("invalid int list value")."""
    def parse(text: str) -> list:
        return [kind(x) for x in text.split(",") if x.strip()]
    parse.__name__ = f"{kind.__name__} list"
    return parse


def add_dataclass_options(ap: argparse.ArgumentParser, cls, skip=()) -> None:
    """An option per field of `cls` (the rule above), typed by its default."""
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default, flag, text = getattr(defaults, f.name), flag_of(f), _plain(f.metadata.get("help", ""))
        if f.metadata.get("positional"):
            listed = isinstance(default, list)
            ap.add_argument(f.name, nargs=("+" if f.metadata.get("required") else "*") if listed else None,
                            type=f.metadata.get("item", str) if listed else type(default),
                            metavar=f.metadata.get("metavar"), help=text)
        elif isinstance(default, dict):
            for name, inner, help_, choices in _overrides(f):
                kind = _boolean if isinstance(inner, bool) else type(inner)
                ap.add_argument("--" + name.replace("_", "-"), dest=f"{f.name}.{name}", type=kind,
                                default=None, choices=choices, help=_with_default(_plain(help_), str(inner)),
                                metavar="true|false" if kind is _boolean else _choices_metavar(choices) if choices
                                else name.upper())
        elif isinstance(default, bool):
            ap.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=text)
        elif isinstance(default, list):
            kind = f.metadata.get("item", str)
            ap.add_argument(flag, dest=f.name, default=default, metavar="A,B,...", type=_list_of(kind),
                            help=_with_default(text, ",".join(map(str, default)) or "none"))
        else:
            choices = f.metadata.get("choices")
            ap.add_argument(flag, dest=f.name, type=type(default), default=default, choices=choices,
                            metavar=_choices_metavar(choices), help=_with_default(text, str(default)))
            if "none" in f.metadata:
                none_flag, none_text = f.metadata["none"]
                ap.add_argument(none_flag, dest=f.name, action="store_const", const=None, help=_plain(none_text))


def dataclass_from_args(cls, args, **extra):
    """An instance of `cls` from the parsed options (and `extra` fields given otherwise). A dict field holds
    only the overrides given that differ from their dataclass's default, so a setting at its default is not
    stored (nor hashed) at all, given or not."""
    given, values = vars(args), {}
    for f in dataclasses.fields(cls):
        if f.metadata.get("keys") is not None:
            values[f.name] = {n: given[f"{f.name}.{n}"] for n, inner, *_ in _overrides(f)
                              if given.get(f"{f.name}.{n}") not in (None, inner)}
        elif f.name in given:
            values[f.name] = given[f.name]
    return cls(**{**values, **extra})


def to_argv(obj, skip=()) -> list[str]:
    """The options that make `add_dataclass_options`' parser give back `obj`: every field not at its default
    (the inverse of dataclass_from_args; tests/test_options.py checks the round trip)."""
    defaults, argv = type(obj)(), []
    for f in dataclasses.fields(obj):  # the arguments first, each given, at its default or not
        if f.metadata.get("positional") and f.name not in skip:
            value = getattr(obj, f.name)
            argv += list(map(str, value)) if isinstance(value, list) else [str(value)]
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if f.name in skip or f.metadata.get("positional") or value == getattr(defaults, f.name):
            continue
        if isinstance(value, dict):
            if f.metadata.get("keys") is None or set(value) - set(f.metadata["names"]):
                raise ValueError(f"{type(obj).__name__}.{f.name} = {value!r}: no options for it")
            for name, inner in value.items():
                argv += ["--" + name.replace("_", "-"), str(inner)]
        elif isinstance(value, bool):
            argv.append(flag_of(f) if value else "--no-" + flag_of(f)[2:])
        elif value is None and "none" in f.metadata:
            argv.append(f.metadata["none"][0])
        elif isinstance(value, list):
            if any("," in str(x) for x in value):
                raise ValueError(f"{type(obj).__name__}.{f.name}: {value!r} has a comma in an item")
            argv += [flag_of(f), ",".join(map(str, value))]
        else:
            argv += [flag_of(f), str(value)]
    return argv


@dataclasses.dataclass
class RunFlags:
    """How one sitting of a command runs, not what it computes (see the module's docstring)."""
    progress: bool = option(True, "a progress bar and lines (--no-progress: none, as in a log)")


def differences(there: dict, now: dict, keys=None) -> list[str]:
    """"name X there, Y now" for each setting (of `keys`, default all of both) that differs between a stored
    run's settings and this one's: how every refused resume names what it refuses."""
    keys = sorted(set(there) | set(now)) if keys is None else keys
    return [f"{k} {there.get(k)!r} there, {now.get(k)!r} now" for k in keys if there.get(k) != now.get(k)]
