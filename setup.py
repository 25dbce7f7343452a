"""zole: one distribution, two installs.

    pip install zole            the torch-free runtime: zole.onnx_runtime and zole-infer run an
                                exported model with onnxruntime, numpy and OpenCV (phones' pairs
                                on a machine without PyTorch)
    pip install 'zole[train]'   everything: training, evaluation, Caffe and ONNX conversion

One distribution with an extra rather than two: the runtime is four modules (zole.onnx_runtime,
zole.zoom, zole.io, zole.cli) of the same package, a second distribution would ship them twice
or split the package, and the extra keeps one version number for both. The ranges here are loose;
requirements.txt pins the project's own machines.
"""
import ast
import re
from pathlib import Path

from setuptools import find_packages, setup

HERE = Path(__file__).resolve().parent
# The version is defined once, in zole/__init__.py.
VERSION = re.search(r'^__version__ = "([^"]+)"$', (HERE / "zole" / "__init__.py").read_text(),
                    re.MULTILINE).group(1)


def _commands() -> dict:
    """zole.commands.COMMANDS (console script -> tool), read without importing zole."""
    tree = ast.parse((HERE / "zole" / "commands.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == "COMMANDS":
            return ast.literal_eval(node.value)
    raise RuntimeError("zole/commands.py defines no COMMANDS")


# zole-scale-diversity -> zole.commands:scale_diversity (zole.commands.function_name).
ENTRY_POINTS = [f"{command} = zole.commands:{command[len('zole-'):].replace('-', '_')}"
                for command in _commands()]


setup(
    name="zole",
    version=VERSION,
    description="Zoom and Learn (Pang et al., CVPR 2018) in PyTorch: DispNetC, Caffe-style layers, "
    "Caffe/ONNX converters and onnxruntime CPU inference",
    # tools/ (scripts in a checkout) is installed as zole.tools for the entry points.
    # prototxt_ref/ is not shipped: only tests read it, zole's code never does.
    packages=find_packages(include=["layers", "layers.*", "zole", "zole.*"]) + ["zole.tools"],
    package_dir={"zole.tools": "tools"},
    package_data={"zole": ["weights/*.pt"]},
    python_requires=">=3.9",
    install_requires=[  # the torch-free runtime
        "numpy>=1.23",
        "onnxruntime>=1.17",
        "opencv-python-headless>=4.7",
        "tqdm>=4.60",
    ],
    extras_require={
        "train": [
            "torch>=2.1",
            "onnx>=1.15",
            "h5py>=3.8",
            "matplotlib>=3.6",
            "numba>=0.59",
        ],
        "test": ["pytest>=7"],
    },
    entry_points={"console_scripts": ENTRY_POINTS},
)
