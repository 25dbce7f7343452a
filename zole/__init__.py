"""Zoom and Learn (Pang et al., CVPR 2018) in PyTorch: DispNetC, Caffe-style layers, Caffe and
ONNX converters, and a torch-free onnxruntime runtime (``zole.onnx_runtime``).

``import zole`` imports no torch: the names below load their module on first use.

    zole.load_checkpoint(path=None)            a DispNetC/DispNetS in eval mode (None: shipped)
    zole.predict(model, left, right, zoom=1)   positive disparity of BGR uint8 images
    zole.export_onnx(model, path)              the deploy pipeline as ONNX (zole.onnx_runtime)

The torch-free install (``pip install zole``) runs ``zole.onnx_runtime`` and ``zole-infer``;
these three need the training extra (``pip install 'zole[train]'``).
"""
import importlib

__version__ = "0.1.0"

# name -> module defining it, imported on first access (PEP 562 module __getattr__).
_LAZY = {
    "load_checkpoint": "zole.checkpoint",
    "predict": "zole.inference",
    "export_onnx": "zole.onnx.export",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'zole' has no attribute {name!r}")
    try:
        module = importlib.import_module(_LAZY[name])
    except ImportError as error:
        raise ImportError(f"zole.{name} needs the training extra ({error}): "
                          "pip install 'zole[train]'") from error
    value = getattr(module, name)
    globals()[name] = value  # the next access skips __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
