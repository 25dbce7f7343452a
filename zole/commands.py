"""Console entry points of the tools (setup.py's ``console_scripts``): ``zole-infer`` is
``python tools/infer_onnx.py``, and so on for every tool in ``COMMANDS``.

The tools stay scripts in ``tools/`` (``python tools/X.py`` works in a checkout); setup.py
installs that folder as the package ``zole.tools`` (``package_dir``), and each entry point
imports its tool only when called, so ``zole-infer`` never imports torch. A tool whose
dependencies are missing (a training tool on the runtime-only install) ends in one line that
names the extra to install.
"""
from __future__ import annotations

import importlib
from typing import Callable, Dict

from zole.cli import run_cli

# console script -> module of tools/ (zole.tools.<module> once installed)
COMMANDS: Dict[str, str] = {
    "zole-infer": "infer_onnx",
    "zole-export": "export_onnx",
    "zole-evaluate": "evaluate",
    "zole-convert": "convert_checkpoint",
    "zole-pretrain": "pretrain",
    "zole-train": "train_zole",
    "zole-premise": "check_premise",
    "zole-reproduce": "reproduce",
    "zole-scale-diversity": "scale_diversity",
    "zole-make-pairs": "make_pairs",
    "zole-domain-stats": "domain_stats",
}


def run_tool(module: str) -> None:
    """Import ``zole.tools.<module>`` and run its ``main`` through ``run_cli`` (which turns a
    missing extra, at the import or later, into one line naming it)."""

    def main(argv):
        return importlib.import_module(f"zole.tools.{module}").main(argv)

    run_cli(main)


def function_name(command: str) -> str:
    """The function of this module that ``command`` runs (setup.py derives the same name)."""
    return command[len("zole-"):].replace("-", "_")


def _entry_point(command: str) -> Callable[[], None]:
    module = COMMANDS[command]

    def main() -> None:
        run_tool(module)

    main.__name__ = main.__qualname__ = function_name(command)
    main.__doc__ = f"``{command}``: tools/{module}.py"
    return main


# The callables setup.py's entry points name (zole.commands:infer, ...): function_name(command).
infer = _entry_point("zole-infer")
export = _entry_point("zole-export")
evaluate = _entry_point("zole-evaluate")
convert = _entry_point("zole-convert")
pretrain = _entry_point("zole-pretrain")
train = _entry_point("zole-train")
premise = _entry_point("zole-premise")
reproduce = _entry_point("zole-reproduce")
scale_diversity = _entry_point("zole-scale-diversity")
make_pairs = _entry_point("zole-make-pairs")
domain_stats = _entry_point("zole-domain-stats")
