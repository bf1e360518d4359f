"""Command-line options generated from a maker's dataclass, so `--help` and the config share one text.

Each field carries its help in `field(metadata={"help": ...})`; bools become `--flag/--no-flag`,
tuples become space-separated lists. Values are validated by the dataclass itself (`__post_init__`).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        help_text = f.metadata.get("help", "")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if required else (f.default if f.default is not dataclasses.MISSING else f.default_factory())
        if not required:
            help_text += f" (default: {' '.join(map(str, default)) if isinstance(default, tuple) else default})"
        kwargs: dict[str, Any] = {"dest": f.name, "help": help_text, "required": required}
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is tuple:
            kwargs.update(nargs="+", type=typing.get_args(kind)[0])
        else:  # int, float, str, Path: argparse converts with the type itself
            kwargs["type"] = kind
        if not required:
            kwargs["default"] = default
        parser.add_argument(flag, **kwargs)


def dataclass_from_args(cls: type, args: argparse.Namespace) -> Any:
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        if isinstance(values[f.name], list):
            values[f.name] = tuple(values[f.name])
    return cls(**values)
