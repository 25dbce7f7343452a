"""Caffe blobs <-> our state_dict, matched by Caffe layer name.

Rules (the model contract of ``zole.models``: every weighted Caffe layer is a module named
exactly as the Caffe layer)::

    <layer>.weight  = blobs[0] of Caffe layer <layer>   (conv: out x in x kH x kW,
    <layer>.bias    = blobs[1]                            deconv: in x out x kH x kW, as Caffe)
    mean[0]         = blobs[2] of img0s_aug, 1x3x1x1     (per-channel mean of the left image)
    mean[1]         = blobs[2] of img1s_aug, 1x3x1x1     (per-channel mean of the right image)

The DataAugmentation layers ``img0s_aug``/``img1s_aug`` normalise the left and the right image;
each holds [0] an iteration counter 1x1x1x1, [1] a per-pixel mean 1x3xHxW and [2] the
per-channel mean 1x3x1x1, the only one DispNetC uses (``mean_per_pixel: false``). Blobs [0] and
[1] are the only known-harmless blobs: they are not loaded. Caffe estimates the two means
separately, over different images, so they differ a little; each is kept for its own image. A
net with ``img0s_aug`` only uses its mean for both images. A legacy (V1 ``layers``) net has no
DataAugmentation layer at all: its mean must be given (``mean=``, ``--mean B G R``).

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
MEAN_LAYERS = (MEAN_LAYER, MEAN_LAYER_RIGHT)  # the rows of the model's mean, left then right
ITERATION_BLOB, PER_PIXEL_MEAN_BLOB, MEAN_BLOB = 0, 1, 2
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
                          target: str = "the model",
                          mean: Optional[Sequence[float]] = None) -> Dict[str, torch.Tensor]:
    """Our state_dict (float32 tensors) from ``net``'s blobs.

    ``expected``: state_dict key -> shape of the target model. ``layer_types``: Caffe type of
    each weighted layer (from ``model.caffe_layers()``); a file layer with a different known
    type is refused (HDF5 keeps no types, so ``""`` is not checked). ``source`` and ``target``
    name both sides in the error message. ``mean``: B, G, R (0..1) for both images of a net
    without DataAugmentation layers (a legacy V1 net); refused for a net that has its own.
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
        if name not in expected_names and name not in MEAN_LAYERS:
            problems.extra.append(f"{name} ({layer.type or 'layer'} with {len(layer.blobs)} "
                                  "blobs)")
    if MEAN_KEY in expected:
        means = _mean_blobs(file_layers, tuple(expected[MEAN_KEY]), mean, source, problems)
        if means is not None:
            state_dict[MEAN_KEY] = means
    problems.raise_if_any(source, target)
    return state_dict


def _tensor(blob: CaffeBlob, shape: Sequence[int]) -> torch.Tensor:
    # Caffe nets are float32: double_data is cast as Caffe's Blob<float>::FromProto does.
    return torch.from_numpy(np.array(blob.data, dtype=np.float32).reshape(tuple(shape)))


def _no_mean_message(source: str) -> str:
    return (f"{source} has no DataAugmentation mean (a legacy V1 net?); pass --mean B G R "
            "(per-channel mean of both images, BGR, 0..1)")


def check_mean(mean: Sequence[float], source: str = "mean") -> np.ndarray:
    """A user's ``--mean B G R`` as 1 x 3 x 1 x 1 float32: three finite values in 0..1 (the
    network sees ``bgr x 1/255 - mean``), or BlobMismatchError."""
    try:
        values = np.asarray(mean, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BlobMismatchError(f"{source}: the mean must be 3 numbers B G R, got "
                                f"{mean!r}") from None
    if values.size != 3 or not np.isfinite(values).all():
        raise BlobMismatchError(f"{source}: the mean must be 3 finite numbers B G R, got "
                                f"{values.tolist()}")
    if values.min() < 0.0 or values.max() > 1.0:
        raise BlobMismatchError(f"{source}: mean {values.tolist()} is outside 0..1; it is in "
                                "units of the image x 1/255 (divide 0..255 values by 255)")
    return values.astype(np.float32).reshape(1, 3, 1, 1)


def _mean_blobs(file_layers: Mapping[str, CaffeLayer], shape: tuple,
                given: Optional[Sequence[float]], source: str,
                problems: _Mismatches) -> Optional[torch.Tensor]:
    """The model's ``mean`` (one row per view) from img0s_aug and img1s_aug, or from ``given``
    when the net has neither."""
    view_shape = (1,) + shape[1:]
    present = [name for name in MEAN_LAYERS if name in file_layers]
    if not present:
        if given is None:
            if problems.missing or problems.extra or problems.wrong:
                problems.missing.append(f"{MEAN_LAYER} ({_no_mean_message(source)})")
                return None
            raise BlobMismatchError(_no_mean_message(source))
        return torch.from_numpy(check_mean(given, source)).expand(shape).clone()
    if given is not None:
        raise BlobMismatchError(f"{source} has its own DataAugmentation mean ({', '.join(present)} "
                                "blob 2); drop --mean")
    means = {}
    for name in present:
        layer = file_layers[name]
        label = f"{name} blob {MEAN_BLOB} (per-channel mean)"
        if len(layer.blobs) <= MEAN_BLOB:
            problems.missing.append(f"{label} {format_shape(view_shape)}")
            continue
        for index in range(MEAN_BLOB + 1, len(layer.blobs)):
            problems.extra.append(f"{name} blob {index} {format_shape(layer.blobs[index].shape)}")
        blob = layer.blobs[MEAN_BLOB]
        if not shape_matches(blob, view_shape):
            problems.wrong.append(f"{label}: {format_shape(blob.shape)} in the file, "
                                  f"{format_shape(view_shape)} in the model")
            continue
        means[name] = _tensor(blob, view_shape)
    if MEAN_LAYER not in present:
        problems.missing.append(f"{MEAN_LAYER} ({MEAN_LAYER_TYPE} mean of the left image, blob "
                                f"{MEAN_BLOB} {format_shape(view_shape)})")
    if len(means) != len(present) or MEAN_LAYER not in means:
        return None
    left = means[MEAN_LAYER]
    return torch.cat([left, means.get(MEAN_LAYER_RIGHT, left)]).reshape(shape)


def caffe_net_from_state_dict(state_dict: Mapping[str, torch.Tensor],
                              layers: Sequence[Tuple[str, str]], *, name: str = "",
                              per_pixel_mean_hw: Tuple[int, int] = PER_PIXEL_MEAN_HW,
                              iteration_count: int = ITERATION_COUNT) -> CaffeNet:
    """The Caffe net whose blobs a deploy DispNetC loads: ``img0s_aug`` and ``img1s_aug`` (rows
    0 and 1 of ``mean``; a mean of 3 values goes to both) then ``layers``,
    ``(caffe_name, caffe_type)`` in prototxt order, each with [weight, bias]. ``state_dict``
    must hold exactly those weights and ``mean``."""
    wanted = {f"{layer}.{param}" for layer, _ in layers for param in BLOB_OF_PARAM} | {MEAN_KEY}
    missing = sorted(wanted - set(state_dict))
    extra = sorted(set(state_dict) - wanted)
    if missing or extra:
        raise BlobMismatchError(f"state_dict does not fit the Caffe layer list: missing "
                                f"{missing or 'none'}, extra {extra or 'none'}")
    means = _numpy(state_dict[MEAN_KEY])
    if means.size not in (3, 3 * len(MEAN_LAYERS)):
        raise BlobMismatchError(f"mean has shape {format_shape(means.shape)}, expected 2x3x1x1 "
                                "(left, right) or 3 values (both)")
    means = np.broadcast_to(means.reshape(-1, 3, 1, 1), (len(MEAN_LAYERS), 3, 1, 1))
    height, width = per_pixel_mean_hw
    net = CaffeNet(name=name)
    for layer_name, mean in zip(MEAN_LAYERS, means):
        mean = np.ascontiguousarray(mean).reshape(1, 3, 1, 1)
        net.layers.append(CaffeLayer(layer_name, MEAN_LAYER_TYPE, [
            CaffeBlob(np.full((1, 1, 1, 1), iteration_count, dtype=np.float32)),
            CaffeBlob(np.ascontiguousarray(np.broadcast_to(mean, (1, 3, height, width)))),
            CaffeBlob(mean),
        ]))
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
