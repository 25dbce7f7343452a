"""An exported (or elsewhere edited / quantised) ONNX model back into a zole state_dict.

``read_onnx_weights(path)`` -> ``(state_dict, config, metadata)`` as every reader of
``zole.checkpoint.FORMATS`` returns. The config (arch, width), the means and the provenance
come from ``metadata_props`` (``zole.onnx_runtime.META_*``, ``META_MEAN_RIGHT``, written by
``zole.onnx.export``); each state_dict tensor is the initializer of the same name, which the
export keeps stable. A model written before the right image had its own mean (no
``META_MEAN_RIGHT``, a 1 x 3 x 1 x 1 ``mean`` initializer) has its one mean for both images.

A statically quantised model (``onnxruntime.quantization``, QDQ format) has no float
initializer ``conv1.weight`` but ``conv1.weight_quantized`` read through a DequantizeLinear
node; such a key is read as that node computes it, ``(q - zero_point) x scale`` per output
channel (``axis``), so a quantised model comes back as the float model it runs. Weights that
``zole.onnx.optimize`` stored rearranged (``<key>/subpixel``, ``<key>/in_<a>_<b>``, as the
quantised export does) or with zero channels (``<name>/padded_<o>_<i>``, the int8 model's) are
put back into the state_dict layout (``unfold_weights``).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Tuple

import numpy as np
import onnx
import torch
from google.protobuf.message import DecodeError
from onnx import numpy_helper

from zole.models import build_model
from zole.onnx.export import META_MEAN_RIGHT
from zole.onnx.optimize import unfold_weights
from zole.onnx.pipeline import MEAN_INITIALIZER
from zole.onnx_runtime import META_ARCH, META_MEAN, META_PROVENANCE, META_WIDTH
from zole.pt_format import CheckpointError, Loaded

__all__ = ["QUANTIZED_SUFFIX", "read_onnx_weights"]

# onnxruntime.quantization names the int8 copy of initializer X "X_quantized".
QUANTIZED_SUFFIX = "_quantized"


def _load(path: Path) -> onnx.ModelProto:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ONNX model file")
    try:
        return onnx.load(str(path))
    except (DecodeError, ValueError, RuntimeError, OSError) as error:
        raise CheckpointError(f"{path}: not a readable ONNX model ({type(error).__name__}: "
                              f"{str(error)[:200]})") from None


def _mean_value(props: Dict[str, str], key: str, path: Path) -> list:
    try:
        mean = json.loads(props[key])
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path}: ONNX metadata is not valid JSON ({error})") from None
    if not (isinstance(mean, list) and len(mean) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in mean)):
        raise CheckpointError(f"{path}: metadata {key} is {mean!r}, not 3 numbers")
    return mean


def _metadata(model: onnx.ModelProto, path: Path) -> Tuple[dict, list, dict]:
    props = {prop.key: prop.value for prop in model.metadata_props}
    missing = [key for key in (META_ARCH, META_WIDTH, META_MEAN) if key not in props]
    if missing:
        raise CheckpointError(f"{path}: ONNX metadata_props lack {missing}; only models written "
                              "by zole (tools/export_onnx.py) carry the model config")
    try:
        width = json.loads(props[META_WIDTH])
        provenance = json.loads(props.get(META_PROVENANCE, "{}"))
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path}: ONNX metadata is not valid JSON ({error})") from None
    if isinstance(width, bool) or not isinstance(width, (int, float)):
        raise CheckpointError(f"{path}: metadata {META_WIDTH} is {width!r}, not a number")
    means = [_mean_value(props, key, path) for key in (META_MEAN, META_MEAN_RIGHT)
             if key in props]
    if not isinstance(provenance, dict):
        raise CheckpointError(f"{path}: metadata {META_PROVENANCE} is not a JSON object")
    if len(means) == 1:  # written when one mean served both images
        means = means * 2
    return {"arch": props[META_ARCH], "width": float(width)}, means, provenance


def _dequantized(model: onnx.ModelProto, arrays: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """``X`` -> DequantizeLinear(X_quantized, scale, zero_point) for every such node whose
    inputs are all initializers."""
    found = {}
    for node in model.graph.node:
        if node.op_type != "DequantizeLinear" or not node.input[0].endswith(QUANTIZED_SUFFIX):
            continue
        if not all(name in arrays for name in node.input if name):
            continue
        values = arrays[node.input[0]].astype(np.float64)
        scale = arrays[node.input[1]].astype(np.float64)
        zero = (arrays[node.input[2]].astype(np.float64) if len(node.input) > 2 and node.input[2]
                else np.zeros_like(scale))
        axis = next((attr.i for attr in node.attribute if attr.name == "axis"), 1)
        if scale.ndim == 1 and values.ndim > 1:  # per channel along ``axis``
            shape = [1] * values.ndim
            shape[axis] = -1
            scale, zero = scale.reshape(shape), zero.reshape(shape)
        found[node.input[0][: -len(QUANTIZED_SUFFIX)]] = ((values - zero) * scale).astype(
            np.float32)
    return found


def read_onnx_weights(path) -> Loaded:
    """``(state_dict, config, metadata)`` of a zole ``.onnx`` model (see the module docstring).
    The state_dict is not checked against the model here; ``zole.checkpoint`` does that."""
    path = Path(path)
    model = _load(path)
    config, mean, provenance = _metadata(model, path)
    arrays = {tensor.name: numpy_helper.to_array(tensor) for tensor in model.graph.initializer}
    arrays.update(_dequantized(model, arrays))
    arrays.update(unfold_weights(arrays))
    try:
        with torch.device("meta"):  # names and shapes only, no 38 M-parameter initialisation
            expected = build_model(config["arch"], width=config["width"]).state_dict()
    except ValueError as error:
        raise CheckpointError(f"{path}: metadata config {config} does not build a model "
                              f"({error})") from None
    stored_mean = np.asarray(mean, dtype=np.float32).reshape(2, 3, 1, 1)
    graph_mean = arrays.get(MEAN_INITIALIZER)  # deploy graphs only; 1 x 3 x 1 x 1 in old ones
    if graph_mean is not None and (graph_mean.size not in (3, 6) or not np.array_equal(
            np.broadcast_to(graph_mean.reshape(-1, 3, 1, 1), stored_mean.shape), stored_mean)):
        raise CheckpointError(f"{path}: metadata {META_MEAN}/{META_MEAN_RIGHT} "
                              f"{stored_mean.reshape(2, 3).tolist()} disagrees with the graph's "
                              f"mean initializer {graph_mean.reshape(-1).tolist()}")
    arrays[MEAN_INITIALIZER] = stored_mean
    # In the model's key order; a key without a tensor is left out for the caller's check.
    state_dict = {key: torch.from_numpy(np.array(arrays[key], copy=True))
                  for key in expected if key in arrays}
    return state_dict, config, provenance
