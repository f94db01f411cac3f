"""Options declared once, as dataclass fields with help text, and turned into CLI flags."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from dataclasses import field
from typing import Any


def option(default: Any, help: str) -> Any:  # noqa: A002 - mirrors argparse
    """A dataclass field with a default and the help text its CLI flag shows."""
    return field(default=default, metadata={"help": help})


def add_options(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = (), prefix: str = "",
                only: tuple[str, ...] = ()) -> None:
    """Add one ``--flag`` per field of dataclass ``cls`` (booleans get ``--x/--no-x``), less ``skip`` (or only
    the fields ``only`` names); ``prefix`` (e.g. ``"energy_"``) goes before each field's name, in the flag and in
    its attribute, for a dataclass whose field names others use too."""
    hints = typing.get_type_hints(cls)
    unknown = set(only) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {', '.join(sorted(unknown))}")
    for f in dataclasses.fields(cls):
        if f.name in skip or (only and f.name not in only):
            continue
        dest = prefix + f.name
        flag = "--" + dest.replace("_", "-")
        help_text = f.metadata.get("help", "")
        kind = hints[f.name]
        if kind is bool:
            parser.add_argument(flag, default=f.default, action=argparse.BooleanOptionalAction, dest=dest,
                                help=help_text)
            continue
        base = _base_type(kind)
        parser.add_argument(flag, type=base, default=f.default, dest=dest,
                            help=f"{help_text} (default: {f.default})")


def from_args(cls: type, args: argparse.Namespace, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from the parsed flags that name its fields (after ``prefix``: :func:`add_options`)."""
    names = {f.name for f in dataclasses.fields(cls)}
    given = vars(args)
    return cls(**{name: given[prefix + name] for name in names if prefix + name in given})


def _base_type(kind: Any) -> Any:
    if isinstance(kind, types.UnionType) or typing.get_origin(kind) is typing.Union:
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        return args[0]
    return kind
