"""Command-line plumbing shared by the tools: flags derived from the config dataclasses,
one-line user errors with exit code 2, and the resolved config written to output folders.

Every setting is defined once, in a dataclass of ``zole.config`` or of the tool's library
module; ``add_dataclass_arguments`` turns its fields into ``--flags`` (nested dataclasses are
flattened: their field names are unique across the tree, which the helper checks).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from typing import Any, Callable, Dict, Iterator, List, Tuple, get_args, get_origin, get_type_hints

__all__ = ["UserError", "add_dataclass_arguments", "dataclass_from_arguments", "run_cli",
           "write_resolved_config", "to_jsonable"]


class UserError(Exception):
    """An error the user can fix (bad path, bad flag value): one line, exit code 2."""


def _leaves(cls, prefix: Tuple[str, ...] = ()) -> Iterator[Tuple[Tuple[str, ...], dataclasses.Field, Any]]:
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            yield from _leaves(kind, prefix + (f.name,))
        else:
            yield prefix + (f.name,), f, kind


def _default(instance, path):
    for name in path:
        instance = getattr(instance, name)
    return instance


def _parser_type(kind) -> Tuple[Callable, int]:
    """argparse type and nargs for a field annotation (tuples of ints/floats take N values)."""
    if get_origin(kind) in (tuple, Tuple):
        args = [a for a in get_args(kind) if a is not Ellipsis]
        return args[0], ("+" if Ellipsis in get_args(kind) else len(args))
    if get_origin(kind) is not None:  # Optional[X]
        inner = [a for a in get_args(kind) if a is not type(None)]
        return inner[0], None
    return kind, None


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls, defaults=None,
                            help_texts: Dict[str, str] = None) -> None:
    """Add one ``--field-name`` flag per leaf field of dataclass ``cls``."""
    defaults = defaults if defaults is not None else cls()
    help_texts = help_texts or {}
    seen = set()
    for path, f, kind in _leaves(cls):
        name = path[-1]
        if name in seen:
            raise ValueError(f"field name {name!r} appears twice in {cls.__name__}: flags would collide")
        seen.add(name)
        value = _default(defaults, path)
        flag = "--" + name.replace("_", "-")
        text = help_texts.get(name, f.metadata.get("help", "")) + f" (default: {value})"
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=text)
            continue
        typ, nargs = _parser_type(kind)
        choices = f.metadata.get("choices")
        parser.add_argument(flag, dest=name, type=typ, nargs=nargs, default=None, choices=choices,
                            metavar=name.upper() if choices is None else None, help=text)


def dataclass_from_arguments(cls, args: argparse.Namespace, base=None):
    """A ``cls`` instance: ``base`` (or the defaults) with every flag given on the command line."""
    base = base if base is not None else cls()
    changes = {}
    for f in dataclasses.fields(cls):
        current = getattr(base, f.name)
        if dataclasses.is_dataclass(current):
            changes[f.name] = dataclass_from_arguments(type(current), args, current)
            continue
        given = getattr(args, f.name, None)
        if given is not None:
            changes[f.name] = tuple(given) if isinstance(given, list) else given
    return dataclasses.replace(base, **changes)


def to_jsonable(value):
    if dataclasses.is_dataclass(value):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def write_resolved_config(folder: str, config, argv: List[str] = None) -> None:
    """Write ``config.json`` (the resolved config) and ``command.sh`` (the exact command line)."""
    os.makedirs(folder, exist_ok=True)
    argv = sys.argv if argv is None else argv
    with open(os.path.join(folder, "config.json"), "w") as fh:
        json.dump(to_jsonable(config), fh, indent=2, sort_keys=True)
        fh.write("\n")
    with open(os.path.join(folder, "command.sh"), "w") as fh:
        fh.write("#!/bin/sh\n# the command that produced this folder\n")
        fh.write(" ".join(shlex.quote(a) for a in [sys.executable] + list(argv)) + "\n")


def run_cli(main: Callable[[List[str]], int], argv: List[str] = None) -> None:
    """Run a tool's main; user errors end in one clear line on stderr and exit code 2."""
    try:
        code = main(sys.argv[1:] if argv is None else argv)
    except (UserError, FileNotFoundError, ValueError) as err:  # errors the user can cause
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except RuntimeError as err:
        if type(err).__name__ != "TrainingDiverged":
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code or 0)
