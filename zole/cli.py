"""Command-line plumbing shared by the tools: flags derived from the config dataclasses,
one-line user errors with exit code 2, output paths checked before the work starts, and the
resolved config written to output folders.

Every setting is defined once, in a dataclass of ``zole.config`` or of the tool's library
module; ``add_dataclass_arguments`` turns its fields into ``--flags`` (nested dataclasses are
flattened: their field names are unique across the tree, which the helper checks).

What ``run_cli`` reports in one line (``error: ...``, exit code 2) and what it lets through
as a traceback:

* ``UserError`` (a ``ValueError``): bad input the user can fix. Checks of user input raise it;
  new code raises nothing else for that.
* ``OSError`` (missing file, permission denied, is a directory, file exists, disk full): the
  line names the path.
* a plain ``ValueError`` only when a ``raise`` statement of zole raised it (the innermost
  frame is in the ``zole`` package or in the tool's own file, stopped at a raise): zole's older
  modules raise ValueError for user errors and are converted to ``UserError`` as they are
  touched. A ValueError from numpy, torch, OpenCV, ``int()`` or the standard library, even
  called from zole, is a bug and keeps its traceback.
* ``ModuleNotFoundError`` of a module of the ``train`` extra (torch, onnx, ...): a runtime-only
  install (``pip install zole``) running a training tool; the line says what to install.
* everything else (TypeError, IndexError, KeyError, RuntimeError, ...) is a bug: traceback.
  ``TrainingDiverged`` alone ends in one line with exit code 1.
"""
from __future__ import annotations

import argparse
import dataclasses
import dis
import json
import os
import shlex
import sys
from typing import (Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple,
                    get_args, get_origin, get_type_hints)

__all__ = ["UserError", "TrainingDiverged", "add_dataclass_arguments", "add_preset_arguments",
           "dataclass_from_arguments", "with_leaves", "run_cli",
           "write_resolved_config", "to_jsonable", "check_writable_output",
           "refuse_overwriting_inputs", "refuse_colliding_outputs", "same_path", "error_line",
           "missing_extra", "TRAIN_EXTRA_MODULES"]

_PACKAGE_DIR = os.path.dirname(os.path.realpath(__file__))
_RAISE = dis.opmap["RAISE_VARARGS"]
# Top-level modules of setup.py's ``train`` extra: the torch-free runtime lacks them.
TRAIN_EXTRA_MODULES = ("torch", "onnx", "h5py", "numba", "matplotlib")


class TrainingDiverged(RuntimeError):
    """A loss, a pseudo ground truth or the weights of a training run became NaN or inf; the
    last good checkpoint is kept (raised by ``zole.training.engine.Trainer``; here, below the
    torch-free runtime, so that ``run_cli`` can name it without importing torch)."""


class UserError(ValueError):
    """Bad input the user can fix (bad path, bad flag value, unusable file): one line, exit
    code 2. A ValueError, so that ``except ValueError`` and ``pytest.raises(ValueError)`` keep
    catching the checks that used to raise ValueError."""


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
                            help_texts: Dict[str, str] = None, presets: Dict[str, Any] = None) -> None:
    """Add one ``--field-name`` flag per leaf field of dataclass ``cls``.

    ``defaults``: the instance whose values --help states as the defaults (e.g. the default
    preset's); ``presets``: {name: instance} of the other presets, whose values --help adds
    where they differ (``(default: 360; --preset paper: 10000)``). A help text that states its
    own default (``(default: ...)``) gets none added."""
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
        text = help_texts.get(name, f.metadata.get("help", ""))
        if "(default:" not in text:
            shown = [f"default: {value}"] + [
                f"--preset {preset}: {_default(instance, path)}"
                for preset, instance in (presets or {}).items()
                if name != "preset" and _default(instance, path) != value]
            text = f"{text} ({'; '.join(shown)})".lstrip()
        if kind is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=text)
            continue
        typ, nargs = _parser_type(kind)
        choices = f.metadata.get("choices")
        parser.add_argument(flag, dest=name, type=typ, nargs=nargs, default=None, choices=choices,
                            metavar=name.upper() if choices is None else None, help=text)


def add_preset_arguments(parser: argparse.ArgumentParser, cls, presets: Dict[str, Any],
                         default: str) -> None:
    """``add_dataclass_arguments`` for a run with presets: the flags show the ``default``
    preset's values, and the other presets' where they differ."""
    others = dict(presets)
    add_dataclass_arguments(parser, cls, defaults=others.pop(default), presets=others)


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


def with_leaves(instance, values: Dict[str, Any]):
    """``instance`` (a dataclass) with the leaf fields that ``values`` names set, nested
    dataclasses included (leaf names are unique across the tree, as the flags derived from
    them are): how a preset, kept as data, applies."""
    remaining = dict(values)

    def replaced(node):
        changes = {}
        for f in dataclasses.fields(node):
            current = getattr(node, f.name)
            if dataclasses.is_dataclass(current):
                changes[f.name] = replaced(current)
            elif f.name in remaining:
                changes[f.name] = remaining.pop(f.name)
        return dataclasses.replace(node, **changes)

    result = replaced(instance)
    if remaining:
        raise ValueError(f"{type(instance).__name__} has no field {', '.join(sorted(remaining))}")
    return result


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


# -- output paths ------------------------------------------------------------------------------
def _identity(path) -> tuple:
    """What makes two paths one file or folder: the inode where it exists (hard links, bind
    mounts), otherwise the real path (symbolic links, ``..``, ``./``)."""
    real = os.path.realpath(os.fspath(path))
    try:
        info = os.stat(real)
    except OSError:  # does not exist yet (or cannot be looked at): compare names
        return ("path", real)
    return ("inode", info.st_dev, info.st_ino)


def same_path(a, b) -> bool:
    """Whether two paths name the same file or folder (see ``_identity``)."""
    return _identity(a) == _identity(b)


def _nearest_existing(path: str) -> str:
    path = os.path.abspath(path)
    while not os.path.lexists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def check_writable_output(path, what: str, folder: bool = False) -> str:
    """Refuse, before any work starts, an output the tool could not write: ``path`` (the file,
    or with ``folder`` the folder, that ``what`` - e.g. ``"--output"`` - names) must be
    writable where it exists, and otherwise its nearest existing ancestor must be a writable
    folder (the tool then creates the missing folders). Raises ``UserError``; returns ``path``.
    """
    if path is None or os.fspath(path) == "":
        raise UserError(f"{what}: give a path")
    path = os.fspath(path)
    if os.path.isdir(path):
        if not folder:
            raise UserError(f"{what} {path} is a folder; give a file name")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UserError(f"{what} {path}: permission denied (the folder is not writable)")
        return path
    if os.path.lexists(path):
        if folder:
            raise UserError(f"{what} {path} is a file, not a folder")
        if not os.access(path, os.W_OK):
            raise UserError(f"{what} {path}: permission denied (the file is not writable)")
    ancestor = _nearest_existing(os.path.dirname(os.path.abspath(path)))
    if not os.path.isdir(ancestor):
        raise UserError(f"{what} {path}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UserError(f"{what} {path}: permission denied (cannot write in {ancestor})")
    return path


def refuse_overwriting_inputs(outputs: Iterable[Tuple[str, Any]],
                              inputs: Iterable[Tuple[str, Any]],
                              reason: str = "the output would overwrite the input") -> None:
    """``UserError`` when an output path is the same file or folder as an input (``same_path``).
    ``outputs``, ``inputs``: (label, path) pairs (a mapping's ``items()``); None paths skipped."""
    sources = {}
    for label, path in inputs:
        if path is not None:
            sources.setdefault(_identity(path), (label, path))
    for label, path in outputs:
        if path is None:
            continue
        found = sources.get(_identity(path))
        if found is not None:
            raise UserError(f"{label} {os.fspath(path)} is {found[0]} {os.fspath(found[1])}: "
                            f"{reason}; choose another path")


def refuse_colliding_outputs(outputs: Iterable[Tuple[str, Any]]) -> None:
    """``UserError`` when two outputs ((label, path) pairs) are one file: one would replace the
    other."""
    seen = {}
    for label, path in outputs:
        if path is None:
            continue
        key = _identity(path)
        if key in seen:
            raise UserError(f"{seen[key]} and {label} both write {os.fspath(path)}: one output "
                            "would replace the other; choose another path for one of them")
        seen[key] = label


# -- one-line errors -------------------------------------------------------------------------------
def error_line(error: BaseException) -> str:
    """The one-line message of a user error (an ``OSError`` names its path)."""
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        where = os.fspath(error.filename)
        if error.filename2 is not None:
            where += f" -> {os.fspath(error.filename2)}"
        text = f"{where}: {error.strerror}"
    else:
        text = str(error) or type(error).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def _raised_by_zole(error: BaseException, main: Callable) -> bool:
    """Whether a ``raise`` statement of zole's code (the package or the tool's file) raised
    ``error``: the innermost frame is there and stopped at a raise. A ValueError that numpy,
    OpenCV or ``int()`` raised while zole called them stops at the call: not ours, a bug."""
    trace = error.__traceback__
    if trace is None:
        return False
    while trace.tb_next is not None:
        trace = trace.tb_next
    code = trace.tb_frame.f_code
    filename = os.path.realpath(code.co_filename)
    tool_code = getattr(main, "__code__", None)
    tool = os.path.realpath(tool_code.co_filename) if tool_code is not None else None
    if filename != tool and not filename.startswith(_PACKAGE_DIR + os.sep):
        return False
    offset = trace.tb_lasti
    return 0 <= offset < len(code.co_code) and code.co_code[offset] == _RAISE


def missing_extra(error: ImportError) -> Optional[str]:
    """The one-line message for a module of the ``train`` extra that is not installed, or None
    (another import error: a bug or a broken install, left to its traceback)."""
    name = (error.name or "").split(".")[0] if isinstance(error, ModuleNotFoundError) else ""
    if name not in TRAIN_EXTRA_MODULES:
        return None
    return (f"{name} is not installed, and this command needs it: pip install 'zole[train]' "
            "(the runtime alone, pip install zole, runs zole-infer)")


def _fail(error: BaseException, code: int) -> None:
    print(f"error: {error_line(error)}", file=sys.stderr)
    sys.exit(code)


def run_cli(main: Callable[[List[str]], int], argv: List[str] = None) -> None:
    """Run a tool's main; user errors end in one clear line on stderr and exit code 2 (the
    rule is in the module docstring), bugs in a traceback."""
    try:
        code = main(sys.argv[1:] if argv is None else argv)
    except (UserError, OSError) as err:  # errors the user can cause
        _fail(err, 2)
    except ModuleNotFoundError as err:
        line = missing_extra(err)
        if line is None:
            raise
        print(f"error: {line}", file=sys.stderr)
        sys.exit(2)
    except ValueError as err:
        if not _raised_by_zole(err, main):
            raise
        _fail(err, 2)
    except TrainingDiverged as err:
        _fail(err, 1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code or 0)
