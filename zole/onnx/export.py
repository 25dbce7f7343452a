"""ONNX export of DispNetC / DispNetS: the bare network and the whole deploy pipeline.

``export_network`` traces the eval forward (``predict_flow1``) with PyTorch's TorchScript
exporter (``dynamo=False``: the torch.export-based exporter needs ``onnxscript``, which this
project does not install; the TorchScript one handles the dynamic H x W here once the
correlation is shape-generic, ``layers.correlation1d._traceable_correlation``). Every weight keeps its state_dict
name as its initializer name (``conv1.weight``, ``deconv5.bias``, ...): the export runs with
``keep_initializers_as_inputs=True``, which skips PyTorch's merging of equal-valued
initializers (all the zero deconvolution biases would otherwise share one tensor), and the
initializers are then removed from the graph inputs again. ``zole.onnx.weights`` reads them
back by name.

``export_onnx`` writes either that network (``raw=True``) or ``zole.onnx.pipeline.deploy_model``
of it, with ``metadata_props`` (``zole.onnx_runtime.META_*``, and ``META_MEAN_RIGHT``): graph kind,
arch, width, the left and the right image's means, provenance (the checkpoint metadata, JSON),
layout and quantisation. A model with NaN / inf weights is refused. A checkpoint file in any
format becomes ``.onnx`` (optionally int8-quantised, ``zole.onnx.quantize``) in
``zole.checkpoint.export_checkpoint`` (``tools/export_onnx.py``): the format registry is above
this package, which imports only ``zole.pt_format`` of the weights modules.
"""
from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Mapping, Optional, Tuple

import numpy as np
import onnx
import torch
from torch import nn

from zole.inference import adapted_size
from zole.io import atomic_write
from zole.models.dispnet import INPUT_MULTIPLE
from zole.onnx.optimize import optimize_for_cpu
from zole.onnx.pipeline import RESIZE_OPSET, deploy_model
from zole.onnx_runtime import (DEPLOY_LAYOUT, GRAPH_DEPLOY, GRAPH_RAW, META_ARCH, META_GRAPH,
                               META_LAYOUT, META_MEAN, META_PROVENANCE, META_QUANTIZATION,
                               META_WIDTH, RAW_INPUTS, RAW_LAYOUT, RAW_OUTPUT)
from zole.pt_format import check_finite

__all__ = ["DEFAULT_OPSET", "TRACE_SIZE", "QUANTIZATION_NONE", "DEFAULT_CALIBRATION_PAIRS",
           "DEFAULT_FLOAT_LAYERS",
           "META_MEAN_RIGHT", "export_network", "export_onnx", "set_metadata"]

# Opset 18: the first with Resize antialias (needed by the deploy pipeline); onnxruntime 1.14+.
DEFAULT_OPSET = RESIZE_OPSET
# The dummy input of a dynamic-shape trace: two different multiples of 64, so that a size
# frozen into the graph by mistake shows up at any other size (the tests run other sizes).
TRACE_SIZE = (128, 192)
QUANTIZATION_NONE = "none"
# Target-domain pairs the int8 ranges are calibrated on (zole.onnx.quantize; defined here, where
# the command line can read it without importing onnxruntime.quantization).
DEFAULT_CALIBRATION_PAIRS = 32
# Layers kept float32 besides predict_flow1 by the int8 recipe (zole.onnx.quantize; defined
# here for the command line, like DEFAULT_CALIBRATION_PAIRS), by the per-layer sensitivity
# sweeps (``zole.onnx.quantize.sensitivity_sweep``, docs/int8.md): on PhoneStereo("val")
# Convolution4 (iconv4) is the one layer whose int8 error costs much (0.185 px of 48 val
# pairs; every other layer <= 0.02 px); on the source domain, whose disparities reach 80 px,
# the flow path at 1/8 and 1/4 resolution too (upsample_flow4to3 0.69 px, Convolution8 =
# iconv2 0.50, upsample_flow3to2 0.17): with the four float32, the source split's int8 EPE
# change falls from +1.70 to +0.60 px (calibrated there), the phone split's stays +0.04. On
# the AVX2 EPYC that cost no time (0.5%); on an AVX-512 VNNI CPU every layer int8 runs 5-10%
# faster (25 Dec 2026), for +0.03-0.04 px on the phone test split: ``--float-layers none``.
DEFAULT_FLOAT_LAYERS: Tuple[str, ...] = ("Convolution4", "Convolution8", "upsample_flow4to3",
                                         "upsample_flow3to2")
# metadata_props key of the right image's mean (JSON, 3 values; img1s_aug). META_MEAN holds the
# left image's, as it did when there was one mean for both (a file without this key).
META_MEAN_RIGHT = "zole.mean_right"


def _check_size(size: Optional[Tuple[int, int]], raw: bool) -> Optional[Tuple[int, int]]:
    if size is None:
        return None
    if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 1
                             for v in size):
        raise ValueError(f"a static export size must be two positive ints (H, W), got {size!r}")
    if raw and (size[0] % INPUT_MULTIPLE or size[1] % INPUT_MULTIPLE):
        raise ValueError(f"a --raw export takes the network's input, whose H x W must be "
                         f"multiples of {INPUT_MULTIPLE}; got {size[0]} x {size[1]} (the deploy "
                         "pipeline, without --raw, takes any size)")
    return int(size[0]), int(size[1])


def _drop_initializer_inputs(model: onnx.ModelProto) -> None:
    weights = {tensor.name for tensor in model.graph.initializer}
    kept = [item for item in model.graph.input if item.name not in weights]
    del model.graph.input[:]
    model.graph.input.extend(kept)


def export_network(model: nn.Module, opset: int = DEFAULT_OPSET,
                   size: Optional[Tuple[int, int]] = None,
                   optimize: bool = True, fold_weights: bool = False) -> onnx.ModelProto:
    """The bare network as ONNX: inputs ``img0``, ``img1`` (N x 3 x H x W preprocessed), output
    ``predict_flow1`` (N x 1 x H/2 x W/2, negative disparity). Dynamic N, H, W unless ``size``
    (H, W, multiples of 64) fixes them with N = 1. ``optimize``: the exact rewrites of
    ``zole.onnx.optimize`` for onnxruntime's CPU kernels, with the rearranged weights stored
    (``fold_weights``, for the quantiser) or computed in the graph from the state_dict-named
    initializers (default). ``model`` is left in its mode."""
    size = _check_size(size, raw=True)
    tensors = list(model.parameters()) + list(model.buffers())
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
        raise ValueError("ONNX export takes a float32 model on the CPU; call "
                         "model.float().cpu() first")
    height, width = size or TRACE_SIZE
    dummy = tuple(torch.zeros(1, 3, height, width) for _ in RAW_INPUTS)
    dynamic = None if size else {
        **{name: {0: "N", 2: "H", 3: "W"} for name in RAW_INPUTS},
        RAW_OUTPUT: {0: "N", 2: "H_half", 3: "W_half"}}
    buffer = io.BytesIO()
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            # Expected and harmless: the input checks of DispNetC.forward become constants,
            # the legacy-exporter notice, and constant folding skipping strided Slices.
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export")
            warnings.filterwarnings("ignore", message=".*Constant folding")
            torch.onnx.export(model, dummy, buffer, dynamo=False, opset_version=int(opset),
                              input_names=list(RAW_INPUTS), output_names=[RAW_OUTPUT],
                              dynamic_axes=dynamic, export_params=True,
                              keep_initializers_as_inputs=True, do_constant_folding=True)
    finally:
        model.train(was_training)
    exported = onnx.load_from_string(buffer.getvalue())
    _drop_initializer_inputs(exported)
    if optimize:
        optimize_for_cpu(exported, fold=fold_weights)
    return exported


def set_metadata(model: onnx.ModelProto, entries: Mapping[str, str]) -> None:
    """Set (or replace) ``metadata_props`` entries of ``model``."""
    kept = [prop for prop in model.metadata_props if prop.key not in entries]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    for key, value in entries.items():
        model.metadata_props.add(key=key, value=str(value))


def _means_of(model: nn.Module) -> np.ndarray:
    """2 x 3 x 1 x 1: the left and the right image's means."""
    return model.mean.detach().to("cpu", torch.float32).numpy().reshape(2, 3, 1, 1)


def export_onnx(model: nn.Module, path, raw: bool = False, opset: int = DEFAULT_OPSET,
                size: Optional[Tuple[int, int]] = None,
                metadata: Optional[Mapping[str, object]] = None, optimize: bool = True,
                fold_weights: bool = False) -> Path:
    """Write ``model`` as ONNX to ``path`` (atomically) and check it with onnx.checker.

    ``raw``: the bare network (``export_network``); otherwise the deploy pipeline (any H x W
    uint8 NHWC pair -> positive disparity N x H x W, ``zole.onnx.pipeline``). ``size``: (H, W)
    for a static-shape export (batch 1). ``metadata``: provenance, stored as JSON.
    ``optimize``, ``fold_weights``: see ``export_network``.
    """
    size = _check_size(size, raw)
    check_finite(model.state_dict(), f"{model.arch} to export as {path}")
    if not raw and opset < RESIZE_OPSET:
        raise ValueError(f"the deploy pipeline needs opset >= {RESIZE_OPSET} (Resize "
                         f"antialias), got {opset}; use raw=True (--raw) for older runtimes")
    network_size = size if raw or size is None else adapted_size(*size)
    network = export_network(model, opset, network_size, optimize, fold_weights)
    means = _means_of(model)
    exported = network if raw else deploy_model(network, means, size)
    left, right = ([float(value) for value in row.reshape(-1)] for row in means)
    set_metadata(exported, {
        META_GRAPH: GRAPH_RAW if raw else GRAPH_DEPLOY,
        META_ARCH: model.arch,
        META_WIDTH: json.dumps(float(model.width)),
        META_MEAN: json.dumps(left),
        META_MEAN_RIGHT: json.dumps(right),
        META_PROVENANCE: json.dumps(dict(metadata or {}), sort_keys=True),
        META_LAYOUT: RAW_LAYOUT if raw else DEPLOY_LAYOUT,
        META_QUANTIZATION: QUANTIZATION_NONE,
    })
    exported.producer_name = "zole"
    onnx.checker.check_model(exported)
    path = Path(path)
    with atomic_write(path) as temporary:
        onnx.save(exported, str(temporary))
    return path
