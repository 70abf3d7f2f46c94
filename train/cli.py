"""Command-line flags generated from the config dataclasses, so a config field, its flag, its
default and its help live in one place (the field's `help` metadata).

    flags = add_config_flags(parser, PPOConfig)           # --num-envs, --lr-init, --rooms, ...
    args = parser.parse_args()
    cfg = config_from_flags(PPOConfig, args, flags)       # the given flags over the defaults

Every field becomes `--field-name` (plus its `aliases` metadata, e.g. `--steps` for
`total_steps`); booleans get `--x / --no-x`; tuples of numbers are comma lists; a nested
dataclass field (`network`) becomes `--network-<field>` flags. Flags default to "not given",
so `given(args, flags)` tells which the user set (what `--resume` checks for conflicts); the
help shows the field's default.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, Callable


def config_field(default, help: str, **meta):
    """A config dataclass field with its command-line help (and optional `aliases`, `choices`, `metavar`,
    `parse`, `items` for its flag)."""
    return dataclasses.field(default=default, metadata=dict(help=help, **meta))


def parse_rooms(text: str) -> tuple[int, ...]:
    """'2,3,4' -> (2, 3, 4): the room counts a world draws from (each 1-4)."""
    try:
        rooms = tuple(int(r) for r in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected room counts like 1 or 2,3,4, got {text!r}") from None
    if not rooms or not all(1 <= r <= 4 for r in rooms):
        raise argparse.ArgumentTypeError(f"room counts must be in 1..4, got {text!r}")
    return rooms


def _number_list(kind: type) -> Callable[[str], tuple]:
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(x) for x in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma list of {kind.__name__}s, got {text!r}") from None

    parse.__name__ = f"{kind.__name__} list"
    return parse


def _parser_for(field: dataclasses.Field, hint) -> dict:
    """argparse keyword arguments that parse one field's values."""
    meta = field.metadata
    if "items" in meta:  # KIND=X items, converted as a whole
        return dict(nargs="+", action=_ItemsAction, convert=meta["items"])
    if "parse" in meta:
        return dict(type=meta["parse"])
    if field.name == "room_counts":
        return dict(type=parse_rooms, metavar="N[,N...]")
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint)
    if optional:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if hint is bool:
        return dict(action=argparse.BooleanOptionalAction)
    if typing.get_origin(hint) is tuple:
        kind = typing.get_args(hint)[0]
        return dict(type=_number_list(kind), metavar=f"{kind.__name__.upper()}[,...]")
    return dict(type=hint, metavar={int: "N", float: "X"}.get(hint, "TEXT"))  # int, float, str


class _ItemsAction(argparse.Action):
    """Converts the flag's list of items with the field's `items` function; its ValueError is a usage error."""

    def __init__(self, *args, convert, **kwargs):
        super().__init__(*args, **kwargs)
        self.convert = convert

    def __call__(self, parser, namespace, values, option_string=None):
        try:
            setattr(namespace, self.dest, self.convert(values))
        except ValueError as e:
            parser.error(str(e))


@dataclasses.dataclass(frozen=True)
class Flag:
    path: tuple[str, ...]  # field names from the top config down (("network", "hidden"))
    dest: str
    option: str


def add_config_flags(parser: argparse.ArgumentParser, cls, *, defaults: dict | None = None, exclude=(),
                     prefix: str = "", title: str | None = None, required=()) -> list[Flag]:  # fmt: skip
    """A flag for every field of dataclass `cls` (but `exclude`) -> the flags, for `config_from_flags`.
    `defaults` overrides the defaults the help shows (a trainer whose defaults differ from the
    dataclass's, e.g. PBT's envs per agent); `required` fields must be given."""
    defaults = defaults or {}
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(title or f"{cls.__name__} fields")
    flags = []
    for field in dataclasses.fields(cls):
        if field.name in exclude:
            continue
        default = defaults.get(field.name, field.default)
        if dataclasses.is_dataclass(hints[field.name]):
            nested = add_config_flags(parser, hints[field.name], prefix=f"{prefix}{field.name}-",
                                      title=f"{field.name}: {field.metadata.get('help', '')}")  # fmt: skip
            flags += [Flag((field.name,) + f.path, f.dest, f.option) for f in nested]
            continue
        option = f"--{prefix}{field.name}".replace("_", "-")
        dest = f"cfg__{prefix}{field.name}".replace("-", "_")
        kwargs = _parser_for(field, hints[field.name])
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        help_text = field.metadata.get("help", "")
        help_text = f"{help_text} (required)" if field.name in required else f"{help_text} (default: {shown})"
        if "choices" in field.metadata:
            kwargs.update(choices=field.metadata["choices"], metavar=None)
        if "metavar" in field.metadata:
            kwargs["metavar"] = field.metadata["metavar"]
        names = [option, *field.metadata.get("aliases", ())]
        group.add_argument(*names, dest=dest, default=None, required=field.name in required,
                           help=help_text.replace("%", "%%"), **kwargs)  # fmt: skip
        flags.append(Flag((field.name,), dest, option))
    return flags


def given(args: argparse.Namespace, flags: list[Flag]) -> dict[tuple[str, ...], Any]:
    """{field path: value} of the flags the user gave."""
    return {f.path: getattr(args, f.dest) for f in flags if getattr(args, f.dest) is not None}


def config_from_flags(cls, args: argparse.Namespace, flags: list[Flag], base=None, **overrides):
    """The config `base` (default: `cls()`) with the given flags, then `overrides`, applied; the
    dataclass validates the result (its ValueError names the field)."""
    values = given(args, flags)
    top = {path[0]: value for path, value in values.items() if len(path) == 1}
    nested: dict[str, dict] = {}
    for path, value in values.items():
        if len(path) == 2:
            nested.setdefault(path[0], {})[path[1]] = value
    base = cls() if base is None else base
    for name, changes in nested.items():
        top[name] = dataclasses.replace(getattr(base, name), **changes)
    return dataclasses.replace(base, **{**top, **overrides})


def conflicts(args: argparse.Namespace, flags: list[Flag], saved, allowed=()) -> list[str]:
    """The options given with values that differ from the saved config `saved` (for `--resume`),
    except the field names in `allowed`."""
    out = []
    for f in flags:
        value = getattr(args, f.dest)
        if value is None or f.path[0] in allowed:
            continue
        current = saved
        for name in f.path:
            current = getattr(current, name)
        if value != current:
            out.append(f"{f.option} {value}")
    return out
