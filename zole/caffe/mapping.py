"""Caffe blobs <-> our state_dict, matched by Caffe layer name.

Rules (the model contract of ``zole.models``: every weighted Caffe layer is a module named
exactly as the Caffe layer)::

    <layer>.weight  = blobs[0] of Caffe layer <layer>   (conv: out x in x kH x kW,
    <layer>.bias    = blobs[1]                            deconv: in x out x kH x kW, as Caffe)
    mean            = blobs[2] of img0s_aug, 1x3x1x1     (per-channel mean in 0..1 units)

The DataAugmentation layers ``img0s_aug``/``img1s_aug`` hold [0] an iteration counter 1x1x1x1,
[1] a per-pixel mean 1x3xHxW and [2] the per-channel mean 1x3x1x1, the only one DispNetC uses
(``mean_per_pixel: false``). Blobs [0] and [1] are the only known-harmless blobs: they are not
loaded. ``img1s_aug``, when present, must agree with ``img0s_aug`` within
``MEAN_AGREEMENT_ATOL`` because our model subtracts one mean from both images.

Layers without blobs (ReLU, Concat, Correlation1D, ...) are ignored. Everything else that does
not fit - a missing layer or blob, a blob our model lacks, a wrong shape or layer type - is
collected and reported by name in one ``BlobMismatchError``: nothing loads partially.
"""
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from zole.config import PretrainConfig
from zole.models import DispNetC, DispNetS

from .errors import BlobMismatchError
from .net import CaffeBlob, CaffeLayer, CaffeNet

MEAN_KEY = "mean"
MEAN_LAYER = "img0s_aug"
MEAN_LAYER_RIGHT = "img1s_aug"
MEAN_LAYER_TYPE = "DataAugmentation"
ITERATION_BLOB, PER_PIXEL_MEAN_BLOB, MEAN_BLOB = 0, 1, 2
# Left and right means are accumulated separately by Caffe over different images; 0.01 in
# 0..1 units (2.6 grey levels) accepts that spread and refuses means that belong to different
# nets.
MEAN_AGREEMENT_ATOL = 0.01
# The per-pixel mean we write is the channel mean repeated over the H x W = 384 x 768 training
# crop of the Caffe recipe: the size a DataAugmentation layer with that crop allocates.
# DispNetC never reads it (mean_per_pixel: false); the dispflownet Caffe copies only blob 2.
PER_PIXEL_MEAN_HW = tuple(PretrainConfig().crop)
# DataAugmentation re-estimates its mean while the counter is at most `recompute_mean`; a count
# past any such setting keeps the loaded mean fixed: the 1.2 M iterations of the Caffe schedule.
ITERATION_COUNT = PretrainConfig().iterations

BLOB_OF_PARAM = {"weight": 0, "bias": 1}
_PARAM_OF_BLOB = {index: name for name, index in BLOB_OF_PARAM.items()}

# conv1 of DispNetC sees one 3-channel image at a time; DispNetS sees both, stacked (6).
_ARCH_OF_CONV1_INPUT = {3: DispNetC.ARCH, 6: DispNetS.ARCH}
# conv1's num_output at width 1.0 (64): width = conv1 output channels / 64.
_CONV1_CHANNELS_AT_WIDTH_1 = DispNetC.layer_spec("conv1").num_output


def format_shape(shape: Sequence[int]) -> str:
    return "x".join(str(int(dim)) for dim in shape) or "()"


def shape_matches(blob: CaffeBlob, shape: Sequence[int]) -> bool:
    """Caffe's ``Blob::ShapeEquals``: a legacy 4-D shape matches a shorter target shape padded
    with leading 1s (a bias of N values stored as 1x1x1xN)."""
    shape = tuple(int(dim) for dim in shape)
    if blob.shape == shape:
        return True
    return blob.legacy_shape and len(shape) <= 4 and blob.shape == (1,) * (4 - len(shape)) + shape


class _Mismatches:
    """Collects every problem so that one error names all of them."""

    def __init__(self):
        self.missing: List[str] = []
        self.extra: List[str] = []
        self.wrong: List[str] = []

    def raise_if_any(self, source: str, target: str):
        parts = [f"{len(items)} {label}: {'; '.join(items)}"
                 for label, items in (("missing", self.missing), ("extra", self.extra),
                                      ("mis-shaped or mis-typed", self.wrong)) if items]
        if parts:
            raise BlobMismatchError(f"{source} does not match {target}: " + " | ".join(parts))


def _layers_with_blobs(net: CaffeNet, problems: _Mismatches) -> Dict[str, CaffeLayer]:
    layers = {}
    for layer in net.layers:
        if not layer.blobs:
            continue
        if layer.name in layers:
            problems.wrong.append(f"{layer.name} (two layers of this name carry blobs)")
        layers[layer.name] = layer
    return layers


def _expected_layers(expected: Mapping[str, Sequence[int]]) -> Dict[str, Dict[int, tuple]]:
    layers: Dict[str, Dict[int, tuple]] = {}
    for key, shape in expected.items():
        if key == MEAN_KEY:
            continue
        layer, _, param = key.rpartition(".")
        if param not in BLOB_OF_PARAM or not layer:
            raise ValueError(f"model parameter {key!r} has no Caffe blob: the model contract "
                             "allows only <caffe layer>.weight, <caffe layer>.bias and mean")
        layers.setdefault(layer, {})[BLOB_OF_PARAM[param]] = tuple(shape)
    return layers


def state_dict_from_caffe(net: CaffeNet, expected: Mapping[str, Sequence[int]], *,
                          layer_types: Optional[Mapping[str, str]] = None,
                          source: str = "Caffe checkpoint",
                          target: str = "the model") -> Dict[str, torch.Tensor]:
    """Our state_dict (float32 tensors) from ``net``'s blobs.

    ``expected``: state_dict key -> shape of the target model. ``layer_types``: Caffe type of
    each weighted layer (from ``model.caffe_layers()``); a file layer with a different known
    type is refused (HDF5 keeps no types, so ``""`` is not checked). ``source`` and ``target``
    name both sides in the error message.
    """
    problems = _Mismatches()
    file_layers = _layers_with_blobs(net, problems)
    state_dict = {}
    for name, blobs in _expected_layers(expected).items():
        layer = file_layers.get(name)
        if layer is None:
            problems.missing.append(
                f"{name} (" + ", ".join(f"{_PARAM_OF_BLOB[index]} {format_shape(shape)}"
                                        for index, shape in sorted(blobs.items())) + ")")
            continue
        wanted_type = (layer_types or {}).get(name)
        if wanted_type and layer.type and layer.type != wanted_type:
            problems.wrong.append(f"{name}: type {layer.type} in the file, {wanted_type} in "
                                  "the model")
        for index, shape in sorted(blobs.items()):
            label = f"{name} blob {index} ({_PARAM_OF_BLOB[index]})"
            if index >= len(layer.blobs):
                problems.missing.append(f"{label} {format_shape(shape)}")
            elif not shape_matches(layer.blobs[index], shape):
                problems.wrong.append(f"{label}: {format_shape(layer.blobs[index].shape)} in "
                                      f"the file, {format_shape(shape)} in the model")
            else:
                key = f"{name}.{_PARAM_OF_BLOB[index]}"
                state_dict[key] = _tensor(layer.blobs[index], shape)
        for index in range(len(layer.blobs)):
            if index not in blobs:
                problems.extra.append(f"{name} blob {index} "
                                      f"{format_shape(layer.blobs[index].shape)}")

    expected_names = set(_expected_layers(expected))
    for name, layer in file_layers.items():
        if name not in expected_names and name not in (MEAN_LAYER, MEAN_LAYER_RIGHT):
            problems.extra.append(f"{name} ({layer.type or 'layer'} with {len(layer.blobs)} "
                                  "blobs)")
    if MEAN_KEY in expected:
        mean = _mean_blob(file_layers, tuple(expected[MEAN_KEY]), problems)
        if mean is not None:
            state_dict[MEAN_KEY] = mean
    problems.raise_if_any(source, target)
    return state_dict


def _tensor(blob: CaffeBlob, shape: Sequence[int]) -> torch.Tensor:
    # Caffe nets are float32: double_data is cast as Caffe's Blob<float>::FromProto does.
    return torch.from_numpy(np.array(blob.data, dtype=np.float32).reshape(tuple(shape)))


def _mean_blob(file_layers: Mapping[str, CaffeLayer], shape: tuple,
               problems: _Mismatches) -> Optional[torch.Tensor]:
    means = {}
    for name in (MEAN_LAYER, MEAN_LAYER_RIGHT):
        layer = file_layers.get(name)
        if layer is None:
            if name == MEAN_LAYER:
                problems.missing.append(f"{MEAN_LAYER} ({MEAN_LAYER_TYPE} mean, blob "
                                        f"{MEAN_BLOB} {format_shape(shape)})")
            continue
        label = f"{name} blob {MEAN_BLOB} (per-channel mean)"
        if len(layer.blobs) <= MEAN_BLOB:
            problems.missing.append(f"{label} {format_shape(shape)}")
            continue
        for index in range(MEAN_BLOB + 1, len(layer.blobs)):
            problems.extra.append(f"{name} blob {index} {format_shape(layer.blobs[index].shape)}")
        blob = layer.blobs[MEAN_BLOB]
        if not shape_matches(blob, shape):
            problems.wrong.append(f"{label}: {format_shape(blob.shape)} in the file, "
                                  f"{format_shape(shape)} in the model")
            continue
        means[name] = _tensor(blob, shape)
    left, right = means.get(MEAN_LAYER), means.get(MEAN_LAYER_RIGHT)
    if left is not None and right is not None:
        if not torch.allclose(left, right, rtol=0.0, atol=MEAN_AGREEMENT_ATOL):
            problems.wrong.append(
                f"{MEAN_LAYER_RIGHT} mean {right.flatten().tolist()} disagrees with "
                f"{MEAN_LAYER} mean {left.flatten().tolist()} by more than "
                f"{MEAN_AGREEMENT_ATOL}")
    return left


def caffe_mean_of_right_image(net: CaffeNet) -> Optional[List[float]]:
    """``img1s_aug``'s per-channel mean as 3 floats, or None (recorded in metadata because our
    model keeps only ``img0s_aug``'s)."""
    for layer in net.layers:
        if layer.name == MEAN_LAYER_RIGHT and len(layer.blobs) > MEAN_BLOB:
            values = np.asarray(layer.blobs[MEAN_BLOB].data, dtype=np.float64).reshape(-1)
            return [float(value) for value in values]
    return None


def caffe_net_from_state_dict(state_dict: Mapping[str, torch.Tensor],
                              layers: Sequence[Tuple[str, str]], *, name: str = "",
                              per_pixel_mean_hw: Tuple[int, int] = PER_PIXEL_MEAN_HW,
                              iteration_count: int = ITERATION_COUNT) -> CaffeNet:
    """The Caffe net whose blobs a deploy DispNetC loads: ``img0s_aug`` and ``img1s_aug`` (the
    same mean in both) then ``layers``, ``(caffe_name, caffe_type)`` in prototxt order, each
    with [weight, bias]. ``state_dict`` must hold exactly those weights and ``mean``."""
    wanted = {f"{layer}.{param}" for layer, _ in layers for param in BLOB_OF_PARAM} | {MEAN_KEY}
    missing = sorted(wanted - set(state_dict))
    extra = sorted(set(state_dict) - wanted)
    if missing or extra:
        raise BlobMismatchError(f"state_dict does not fit the Caffe layer list: missing "
                                f"{missing or 'none'}, extra {extra or 'none'}")
    mean = _numpy(state_dict[MEAN_KEY])
    if mean.size != 3:
        raise BlobMismatchError(f"mean has shape {format_shape(mean.shape)}, expected 3 values "
                                "(1x3x1x1)")
    mean = mean.reshape(1, 3, 1, 1)
    height, width = per_pixel_mean_hw
    mean_blobs = [
        CaffeBlob(np.full((1, 1, 1, 1), iteration_count, dtype=np.float32)),
        CaffeBlob(np.ascontiguousarray(np.broadcast_to(mean, (1, 3, height, width)))),
        CaffeBlob(mean),
    ]
    net = CaffeNet(name=name)
    for layer_name in (MEAN_LAYER, MEAN_LAYER_RIGHT):
        net.layers.append(CaffeLayer(layer_name, MEAN_LAYER_TYPE, list(mean_blobs)))
    for layer_name, layer_type in layers:
        net.layers.append(CaffeLayer(layer_name, layer_type, [
            CaffeBlob(_numpy(state_dict[f"{layer_name}.{param}"])) for param in BLOB_OF_PARAM]))
    return net


def _numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().to("cpu", torch.float32).numpy()


def infer_config(net: CaffeNet, source: str = "Caffe checkpoint") -> Dict[str, object]:
    """``{"arch", "width"}`` from the blob shapes: conv1's input channels give the architecture
    (3: DispNetC, which must have conv_redir; 6: DispNetS), its output channels / 64 the
    width."""
    layers = {layer.name: layer for layer in net.layers if layer.blobs}
    conv1 = layers.get("conv1")
    if conv1 is None or conv1.blobs[0].data.ndim != 4:
        raise BlobMismatchError(f"{source}: cannot tell the architecture, there is no conv1 "
                                "layer with a 4-D weight blob")
    out_channels, in_channels = conv1.blobs[0].shape[:2]
    arch = _ARCH_OF_CONV1_INPUT.get(in_channels)
    if arch is None:
        raise BlobMismatchError(f"{source}: conv1 takes {in_channels} input channels; DispNetC "
                                "takes 3 (each image), DispNetS 6 (both images stacked)")
    if arch == DispNetC.ARCH and "conv_redir" not in layers:
        raise BlobMismatchError(f"{source}: conv1 takes 3 channels as in DispNetC, but there is "
                                "no conv_redir layer")
    if out_channels == 0:
        raise BlobMismatchError(f"{source}: conv1 has no output channels")
    return {"arch": arch, "width": out_channels / _CONV1_CHANNELS_AT_WIDTH_1}
