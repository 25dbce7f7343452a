"""The package's face: ``import zole`` (light, lazy names, version), the torch-free install,
the console entry points and the wheel that ships them."""
import email
import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import zole
import zole.commands
from zole.cli import TRAIN_EXTRA_MODULES

ROOT = Path(__file__).resolve().parents[1]


def _python(code, env=None):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env=env, cwd=ROOT)


def test_import_zole_imports_no_torch():
    result = _python("import sys, zole\n"
                     "print(zole.__version__, sorted(m for m in sys.modules\n"
                     "      if m.split('.')[0] in ('torch', 'onnx', 'numba', 'cv2', 'numpy')))")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [zole.__version__, "[]"]


def test_lazy_names_resolve_to_their_modules():
    from zole.checkpoint import load_checkpoint
    from zole.inference import predict
    from zole.onnx.export import export_onnx

    assert zole.load_checkpoint is load_checkpoint
    assert zole.predict is predict
    assert zole.export_onnx is export_onnx
    assert {"__version__", "load_checkpoint", "predict", "export_onnx"} <= set(zole.__all__)
    assert {"load_checkpoint", "predict", "export_onnx"} <= set(dir(zole))
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        zole.nothing  # noqa: B018


def test_the_version_is_the_installed_distributions():
    from importlib import metadata

    assert metadata.version("zole") == zole.__version__


def test_the_runtime_imports_without_the_training_extra(no_training_extra):
    result = _python("import zole, zole.cli, zole.io, zole.onnx_runtime, zole.commands\n"
                     "try:\n"
                     "    zole.predict\n"
                     "except ImportError as error:\n"
                     "    print(error)\n", env=no_training_extra)
    assert result.returncode == 0, result.stderr
    assert "zole.predict needs the training extra" in result.stdout
    assert "pip install 'zole[train]'" in result.stdout


def test_a_training_command_without_torch_says_what_to_install(no_training_extra):
    result = _python("import sys; from zole.commands import export\n"
                     "sys.argv = ['zole-export', '--output', 'x.onnx']; export()",
                     env=no_training_extra)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: torch is not installed"), lines
    assert "pip install 'zole[train]'" in lines[0]


def test_zole_infer_entry_point_runs_without_torch(no_training_extra):
    result = _python("import sys; from zole.commands import infer\n"
                     "sys.argv = ['zole-infer', '--help']; infer()", env=no_training_extra)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: zole-infer")


def test_every_tool_has_an_entry_point_that_resolves():
    tools = {path.stem for path in (ROOT / "tools").glob("*.py") if path.stem != "__init__"}
    assert set(zole.commands.COMMANDS.values()) == tools
    for command, module in zole.commands.COMMANDS.items():
        assert command.startswith("zole-")
        function = getattr(zole.commands, zole.commands.function_name(command))
        assert callable(function) and module in function.__doc__
        # the module the entry point imports (zole.tools, installed from tools/)
        spec = importlib.util.find_spec(f"zole.tools.{module}")
        assert spec is not None and Path(spec.origin) == ROOT / "tools" / f"{module}.py"


def _wheel(tmp_path):
    """``pip wheel`` of a copy of the project (the build writes build/ and *.egg-info)."""
    source = tmp_path / "source"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in ("zole", "layers", "tools"):
        shutil.copytree(ROOT / name, source / name, ignore=ignore)
    for name in ("setup.py", "README.md"):
        shutil.copy(ROOT / name, source / name)
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                             "--no-build-isolation", "-q", "-w", str(tmp_path / "dist"),
                             str(source)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    (wheel,) = (tmp_path / "dist").glob("zole-*.whl")
    return zipfile.ZipFile(wheel)


def test_the_wheel_ships_the_tools_their_entry_points_and_a_torch_free_core(tmp_path):
    wheel = _wheel(tmp_path)
    names = set(wheel.namelist())
    for module in zole.commands.COMMANDS.values():
        assert f"zole/tools/{module}.py" in names
    assert {"zole/commands.py", "zole/onnx_runtime.py", "layers/__init__.py"} <= names
    assert not any(name.startswith(("prototxt_ref/", "tests/", "tools/")) for name in names)
    if (ROOT / "zole" / "weights" / "zole_dispnetc.pt").is_file():
        assert "zole/weights/zole_dispnetc.pt" in names
    info = f"zole-{zole.__version__}.dist-info"
    scripts = wheel.read(f"{info}/entry_points.txt").decode()
    for command in zole.commands.COMMANDS:
        assert f"{command} = zole.commands:{zole.commands.function_name(command)}" in scripts
    metadata = email.message_from_bytes(wheel.read(f"{info}/METADATA"))
    requires = metadata.get_all("Requires-Dist")
    plain = {r.split(";")[0].split(">")[0].split("=")[0].strip() for r in requires if ";" not in r}
    assert plain == {"numpy", "onnxruntime", "opencv-python-headless", "tqdm"}
    train = {r.split(">")[0].strip() for r in requires if 'extra == "train"' in r}
    assert train == set(TRAIN_EXTRA_MODULES)
