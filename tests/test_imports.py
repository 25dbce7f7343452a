"""How zole's modules import each other: no cycles (an import hidden in a function counts),
the weights modules one way (the format registry ``zole.checkpoint`` above ``zole.pt_format``
and ``zole.onnx``), evaluation without training code, and every module importable on its own
in a fresh interpreter, in a fixed order."""
import ast
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Set

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(path): path for path in sorted((ROOT / "zole").rglob("*.py"))}


def _imports(name: str, path: Path) -> Set[str]:
    """The zole modules ``path`` imports anywhere in its body (functions included)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return {module for module in found if module in MODULES and module != name}


GRAPH: Dict[str, Set[str]] = {name: _imports(name, path) for name, path in MODULES.items()}


def _reachable(start: str) -> Set[str]:
    seen, todo = set(), [start]
    while todo:
        for module in GRAPH[todo.pop()] - seen:
            seen.add(module)
            todo.append(module)
    return seen


def test_the_graph_is_read():
    assert len(MODULES) > 40
    assert "zole.pt_format" in GRAPH["zole.checkpoint"]
    assert "zole.onnx.weights" in GRAPH["zole.checkpoint"]  # the import inside _load_onnx
    assert GRAPH["zole.experiments.zole_report"] >= {"zole.report", "zole.training.zole_train"}


def _shortest_way_back(module: str) -> List[str]:
    """module -> ... -> module, breadth first."""
    paths, seen = [[module]], set()
    while paths:
        path = paths.pop(0)
        for nxt in sorted(GRAPH[path[-1]]):
            if nxt == module:
                return path + [module]
            if nxt not in seen:
                seen.add(nxt)
                paths.append(path + [nxt])
    return []


def test_no_module_imports_itself_back():
    cycles = [" -> ".join(_shortest_way_back(module)) for module in sorted(GRAPH)
              if module in _reachable(module)]
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_weights_modules_import_one_way():
    onnx_modules = [name for name in GRAPH if name.startswith("zole.onnx.")]
    assert len(onnx_modules) >= 5
    for name in onnx_modules + ["zole.pt_format"]:
        assert "zole.checkpoint" not in _reachable(name), name
    assert not any(module.startswith("zole.onnx") for module in _reachable("zole.pt_format"))
    # the torch-free runtime: the I/O, the zoom and the CLI helpers, nothing with torch
    assert _reachable("zole.onnx_runtime") == {"zole.cli", "zole.io", "zole.zoom"}


@pytest.mark.parametrize("name", ["zole.evaluation", "zole.experiments.scale_diversity", "zole.baselines",
                                  "zole.report", "zole.devices", "zole.inference"])
def test_evaluation_imports_no_training_code(name):
    assert not any(module.startswith("zole.training") for module in _reachable(name))


def test_evaluate_tool_imports_no_training_code():
    tool = ROOT / "tools" / "evaluate.py"
    imported = set()
    for node in ast.walk(ast.parse(tool.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module)
    assert imported & set(MODULES)
    for module in imported & set(MODULES):
        assert not any(m.startswith("zole.training") for m in _reachable(module) | {module})


@pytest.mark.parametrize("order", ["sorted", "reversed"])
def test_every_module_imports_in_a_fresh_interpreter(order):
    names = sorted(MODULES, reverse=order == "reversed")
    code = ("import importlib, sys\n"
            f"for name in {names!r}:\n"
            "    importlib.import_module(name)\n"
            "print(len([m for m in sys.modules if m.split('.')[0] == 'zole']))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert int(result.stdout.split()[-1]) >= len(MODULES)
