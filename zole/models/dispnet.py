"""DispNetC and DispNetS (Mayer et al., CVPR 2016) as in the Caffe release "dispflownet-release".

Every weighted Caffe layer is an ``nn.Conv2d`` ("Convolution") or ``nn.ConvTranspose2d``
("Deconvolution") child named exactly as in the release's prototxt, so a converted
``.caffemodel`` maps 1:1 onto ``state_dict`` (``<name>.weight``, ``<name>.bias``, and the
``mean`` buffer, 2 x 3 x 1 x 1: row 0 is blob 2 of the ``img0s_aug`` DataAugmentation layer, which
normalises the left image, row 1 blob 2 of ``img1s_aug``, which normalises the right one). Weight
layouts are Caffe's: convolution (out, in, kH, kW), deconvolution (in, out, kH, kW).

The network is written once, as a class-level table (``LAYER_TABLE``) of the Caffe layers in
prototxt order with kernel, stride, pad, num_output (at width 1.0), bottoms and tops. The
constructor builds the modules from it and ``forward`` runs it, and the tests check the
reference prototxts in ``prototxt_ref/`` against the same table, so code and Caffe net cannot
drift apart. A table row's ``bottoms`` holds one tuple per application of the layer: the blobs
Caffe concatenates (``Concat``, axis 1) in that order to form its input. ``conv1`` and ``conv2``
of DispNetC have two applications (left and right image) with one set of weights.

Blobs of DispNetC (B x C x H x W; input H, W multiples of 64)::

    img0, img1          B x 3 x H x W        x 1/255 - mean[0] (left), mean[1] (right)
    conv1a, conv1b      B x 64 x H/2 x W/2   conv 7/2/3, shared
    conv2a, conv2b      B x 128 x H/4        conv 5/2/2, shared
    corr                B x 81 x H/4         Correlation1D(conv2a, conv2b), pad 40, max_disp. 40
    conv_redir          B x 64 x H/4         conv 1/1/0 of conv2a
    conv3 .. conv6_1    .. B x 1024 x H/64   on [corr, conv_redir] (145 channels)
    predict_flow6 .. 1  B x 1 x H/64 .. H/2  NEGATIVE disparity in input pixels, no activation

Leaky ReLU (negative_slope 0.1) follows every encoder convolution and every ``deconvN``
(18 applications in DispNetC); there is none on ``corr``, the iconv layers ``Convolution2, 4, 6,
8, 10``, the predictions and ``upsample_flow*``.

DispNetS ("DispNet" of the release) feeds the 6-channel concatenation [img0, img1] to one
encoder ``conv1`` .. ``conv6_1`` (same names and sizes, no ``corr``/``conv_redir``, so ``conv3``
sees ``conv2``'s 128 channels); its level-2 and level-1 concatenations use ``conv2`` and
``conv1``, as in the release's DispNet deploy prototxt. The decoder is identical.

``width`` scales every channel count for CPU-sized models: num_output -> max(1, round(c width)).
The correlation's 81 channels, the 1-channel predictions and the 1 -> 1 ``upsample_flow*``
layers do not scale. width 1.0 is the paper's network. A Caffe file records no width; the
checkpoint code reads it back as conv1's channels / 64, so widths that are multiples of 1/64
(0.125, 0.25, ...) survive a round trip through .caffemodel.

Initialisation is the release's train.prototxt: weight_filler msra (N(0, 2 / fan_in)), bias_filler
constant 0. Deconvolution biases have lr_mult 0 and stay at zero (requires_grad False);
``zole.models.param_groups`` gives the optimiser the lr_mult / decay_mult of every other blob.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from layers import Correlation1D

__all__ = [
    "INPUT_MULTIPLE", "LEAKY_SLOPE", "PREDICTIONS", "ROLE_PARAMS", "VIEWS", "LayerSpec",
    "CorrelationSpec",
    "DispNetC", "DispNetS", "build_model", "compute_channel_mean", "preprocess",
]

# H and W of the network input must be multiples of 2^6: six stride-2 stages down to
# predict_flow6 and back up through five 2x deconvolutions.
INPUT_MULTIPLE = 64
# Caffe ReLU layers of the release: relu_param { negative_slope: 0.1 }.
LEAKY_SLOPE = 0.1
# Caffe's Eltwise coeff 0.00392156862745098 in front of img0s_aug / img1s_aug.
INPUT_SCALE = 1.0 / 255.0
# The two views, in the order of the rows of the ``mean`` buffer: img0 / img0s_aug is the left
# image, img1 / img1s_aug the right one.
VIEWS = ("left", "right")
# The six prediction blobs, coarse to fine (loss6 .. loss1 of the train prototxt).
PREDICTIONS = ("predict_flow6", "predict_flow5", "predict_flow4", "predict_flow3",
               "predict_flow2", "predict_flow1")

CONVOLUTION, DECONVOLUTION, CORRELATION = "Convolution", "Deconvolution", "Correlation1D"

# Roles of the weighted layers and the release's `param` blocks for them, (lr_mult, decay_mult)
# of blob 0 (weight) and blob 1 (bias). Only encoder weights decay; decoder weights do not;
# deconvolution biases never learn (lr_mult 0, constant filler 0: they stay zero).
ROLE_PARAMS: Dict[str, Tuple[Tuple[float, float], Tuple[float, float]]] = {
    "encoder": ((1.0, 1.0), (1.0, 0.0)),        # conv1 .. conv6_1, conv_redir; + leaky ReLU
    "upconv": ((1.0, 0.0), (0.0, 0.0)),         # deconv5 .. deconv1, Deconvolution; + leaky ReLU
    "upsample_flow": ((1.0, 0.0), (0.0, 0.0)),  # upsample_flowXtoY, Deconvolution 1 -> 1, linear
    "iconv": ((1.0, 0.0), (1.0, 0.0)),          # Convolution2, 4, 6, 8, 10, linear
    "predict": ((1.0, 0.0), (1.0, 0.0)),        # Convolution1, 3, 5, 7, 9, 11 -> predict_flowN
}
_ACTIVATED_ROLES = ("encoder", "upconv")
_UNSCALED_ROLES = ("predict", "upsample_flow")


@dataclass(frozen=True)
class LayerSpec:
    """One weighted Caffe layer: its prototxt name, type and convolution_param."""

    name: str
    type: str                              # "Convolution" | "Deconvolution"
    kernel_size: int
    stride: int
    pad: int
    num_output: int                        # at width 1.0
    bottoms: Tuple[Tuple[str, ...], ...]   # per application: blobs concatenated (Concat axis 1)
    tops: Tuple[str, ...]                  # one per application
    role: str                              # key of ROLE_PARAMS

    @property
    def leaky_relu(self) -> bool:
        """Followed by a Caffe ReLU with negative_slope 0.1 on each top."""
        return self.role in _ACTIVATED_ROLES

    @property
    def weight_mult(self) -> Tuple[float, float]:
        return ROLE_PARAMS[self.role][0]

    @property
    def bias_mult(self) -> Tuple[float, float]:
        return ROLE_PARAMS[self.role][1]

    def out_channels(self, width: float) -> int:
        if self.role in _UNSCALED_ROLES:
            return self.num_output
        return scaled_channels(self.num_output, width)


@dataclass(frozen=True)
class CorrelationSpec:
    """Caffe ``Correlation1D`` layer: correlation_param and its two bottoms (left, right)."""

    name: str
    bottoms: Tuple[str, str]
    top: str
    pad: int
    kernel_size: int
    max_displacement: int
    stride_1: int
    stride_2: int
    type: str = CORRELATION

    @property
    def num_output(self) -> int:
        return 2 * (self.max_displacement // self.stride_2) + 1


def scaled_channels(channels: int, width: float) -> int:
    return max(1, int(round(channels * width)))


def _conv(name, kernel, stride, pad, num_output, bottoms, tops, role) -> LayerSpec:
    return LayerSpec(name, CONVOLUTION, kernel, stride, pad, num_output,
                     tuple(tuple(b) for b in bottoms), tuple(tops), role)


def _deconv(name, num_output, bottom, top, role) -> LayerSpec:
    # Every deconvolution of the release is kernel 4, stride 2, pad 1: exactly 2x upsampling.
    return LayerSpec(name, DECONVOLUTION, 4, 2, 1, num_output, ((bottom,),), (top,), role)


def _decoder(skip2: str, skip1: str) -> Tuple[LayerSpec, ...]:
    """The release's decoder, levels 6 -> 1, in train.prototxt order. ``skip2``/``skip1``: the
    encoder blobs concatenated at levels 2 and 1 (conv2a/conv1a in DispNetC)."""
    def predict(name, bottom, top):
        return _conv(name, 3, 1, 1, 1, [(bottom,)], [top], "predict")

    def iconv(name, num_output, bottoms, top):
        return _conv(name, 3, 1, 1, num_output, [bottoms], [top], "iconv")

    return (
        predict("Convolution1", "conv6_1", "predict_flow6"),
        _deconv("deconv5", 512, "conv6_1", "deconv5", "upconv"),
        _deconv("upsample_flow6to5", 1, "predict_flow6", "upsampled_flow6_to_5", "upsample_flow"),
        iconv("Convolution2", 512, ("conv5_1", "deconv5", "upsampled_flow6_to_5"), "concat5"),
        predict("Convolution3", "concat5", "predict_flow5"),
        _deconv("deconv4", 256, "concat5", "deconv4", "upconv"),
        _deconv("upsample_flow5to4", 1, "predict_flow5", "upsampled_flow5_to_4", "upsample_flow"),
        iconv("Convolution4", 256, ("conv4_1", "deconv4", "upsampled_flow5_to_4"), "concat4"),
        predict("Convolution5", "concat4", "predict_flow4"),
        _deconv("deconv3", 128, "concat4", "deconv3", "upconv"),
        _deconv("upsample_flow4to3", 1, "predict_flow4", "upsampled_flow4_to_3", "upsample_flow"),
        iconv("Convolution6", 128, ("conv3_1", "deconv3", "upsampled_flow4_to_3"), "concat3"),
        predict("Convolution7", "concat3", "predict_flow3"),
        _deconv("deconv2", 64, "concat3", "deconv2", "upconv"),
        _deconv("upsample_flow3to2", 1, "predict_flow3", "upsampled_flow3_to_2", "upsample_flow"),
        iconv("Convolution8", 64, (skip2, "deconv2", "upsampled_flow3_to_2"), "concat2"),
        predict("Convolution9", "concat2", "predict_flow2"),
        _deconv("deconv1", 32, "concat2", "deconv1", "upconv"),
        _deconv("upsample_flow2to1", 1, "predict_flow2", "upsampled_flow2_to_1", "upsample_flow"),
        iconv("Convolution10", 32, (skip1, "deconv1", "upsampled_flow2_to_1"), "concat1"),
        predict("Convolution11", "concat1", "predict_flow1"),
    )


def _encoder_tail(first: str) -> Tuple[LayerSpec, ...]:
    """conv3 .. conv6_1; ``first`` is conv3's input (the blobs concatenated)."""
    return (
        _conv("conv3", 5, 2, 2, 256, [first], ["conv3"], "encoder"),
        _conv("conv3_1", 3, 1, 1, 256, [("conv3",)], ["conv3_1"], "encoder"),
        _conv("conv4", 3, 2, 1, 512, [("conv3_1",)], ["conv4"], "encoder"),
        _conv("conv4_1", 3, 1, 1, 512, [("conv4",)], ["conv4_1"], "encoder"),
        _conv("conv5", 3, 2, 1, 512, [("conv4_1",)], ["conv5"], "encoder"),
        _conv("conv5_1", 3, 1, 1, 512, [("conv5",)], ["conv5_1"], "encoder"),
        _conv("conv6", 3, 2, 1, 1024, [("conv5_1",)], ["conv6"], "encoder"),
        _conv("conv6_1", 3, 1, 1, 1024, [("conv6",)], ["conv6_1"], "encoder"),
    )


_DISPNETC_TABLE = (
    _conv("conv1", 7, 2, 3, 64, [("img0",), ("img1",)], ["conv1a", "conv1b"], "encoder"),
    _conv("conv2", 5, 2, 2, 128, [("conv1a",), ("conv1b",)], ["conv2a", "conv2b"], "encoder"),
    CorrelationSpec("corr", ("conv2a", "conv2b"), "corr", pad=40, kernel_size=1,
                    max_displacement=40, stride_1=1, stride_2=1),
    _conv("conv_redir", 1, 1, 0, 64, [("conv2a",)], ["conv_redir"], "encoder"),
) + _encoder_tail(("corr", "conv_redir")) + _decoder("conv2a", "conv1a")

_DISPNETS_TABLE = (
    _conv("conv1", 7, 2, 3, 64, [("img0", "img1")], ["conv1"], "encoder"),
    _conv("conv2", 5, 2, 2, 128, [("conv1",)], ["conv2"], "encoder"),
) + _encoder_tail(("conv2",)) + _decoder("conv2", "conv1")

TableEntry = Union[LayerSpec, CorrelationSpec]


def preprocess(bgr: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """What Caffe's conv1 sees: ``bgr x 1/255 - mean`` (Eltwise coeff 1/255, then a
    DataAugmentation layer's per-channel mean, 3 values). ``bgr``: B x 3 x H x W float, BGR
    0..255."""
    if bgr.dim() != 4 or bgr.shape[1] != 3:
        raise ValueError(f"preprocess expects B x 3 x H x W BGR images, got {tuple(bgr.shape)}")
    if not bgr.is_floating_point():
        raise ValueError(f"preprocess expects a floating point tensor (0..255), got {bgr.dtype}")
    if mean.numel() != 3:
        # A model's 2 x 3 x 1 x 1 buffer would broadcast over a batch of 2 without complaint.
        raise ValueError(f"preprocess takes one view's mean (3 values), got shape "
                         f"{tuple(mean.shape)}; use model.preprocess(bgr, view)")
    return bgr * INPUT_SCALE - mean.reshape(1, 3, 1, 1).to(bgr.dtype)


def compute_channel_mean(images: Iterable) -> torch.Tensor:
    """Per-channel mean (1 x 3 x 1 x 1 float32, BGR, 0..1 units) of ``images``, the value Caffe's
    DataAugmentation layer estimates over the first training batches (``recompute_mean``) and
    stores as blob 2: a row of a model's ``mean`` (row 0 from left images, row 1 from right
    ones). Every pixel has the same weight.

    ``images`` yields BGR images in 0..255: numpy H x W x 3 or N x H x W x 3 (any dtype), or
    torch 3 x H x W or B x 3 x H x W.
    """
    total = np.zeros(3, dtype=np.float64)
    count = 0
    for index, image in enumerate(images):
        if isinstance(image, torch.Tensor):
            array = image.detach().to("cpu", torch.float64)
            if array.dim() == 3:
                array = array.unsqueeze(0)
            if array.dim() != 4 or array.shape[1] != 3:
                raise ValueError(f"compute_channel_mean: image {index} is a tensor of shape "
                                 f"{tuple(image.shape)}, expected 3 x H x W or B x 3 x H x W")
            total += array.sum(dim=(0, 2, 3)).numpy()
            count += array.shape[0] * array.shape[2] * array.shape[3]
        elif isinstance(image, np.ndarray):
            if image.ndim not in (3, 4) or image.shape[-1] != 3:
                raise ValueError(f"compute_channel_mean: image {index} is an array of shape "
                                 f"{image.shape}, expected H x W x 3 or N x H x W x 3")
            pixels = image.reshape(-1, 3)
            total += pixels.sum(axis=0, dtype=np.float64)
            count += pixels.shape[0]
        else:
            raise TypeError(f"compute_channel_mean: image {index} is a {type(image).__name__}, "
                            "expected a numpy array or a torch tensor")
    if count == 0:
        raise ValueError("compute_channel_mean: no images (or only empty ones) were given")
    mean = total / count * INPUT_SCALE
    return torch.tensor(mean, dtype=torch.float32).reshape(1, 3, 1, 1)


def _msra_(weight: torch.Tensor) -> None:
    """Caffe's MSRAFiller (variance_norm FAN_IN): N(0, 2 / fan_in) with fan_in = count / shape[0]
    of the Caffe blob (conv: in kH kW; deconvolution, blob in x out x kH x kW: out kH kW)."""
    fan_in = weight.numel() // weight.shape[0]
    nn.init.normal_(weight, 0.0, math.sqrt(2.0 / fan_in))


def _activated(entry: LayerSpec, y: torch.Tensor) -> torch.Tensor:
    """A layer's output after its leaky ReLU, if it has one (in place: the output is new)."""
    return F.leaky_relu(y, LEAKY_SLOPE, inplace=True) if entry.leaky_relu else y


class _DispNet(nn.Module):
    """The table-driven network shared by DispNetC and DispNetS (see the module docstring)."""

    ARCH: str = ""
    LAYER_TABLE: Tuple[TableEntry, ...] = ()
    # Speed only: on CPU, feed the convolutions NHWC (channels_last) activations, which oneDNN
    # runs 1.3-1.5x faster than NCHW here (benchmarks/bench_model.py compares both). The
    # weights keep Caffe's layout either way; results agree to float rounding.
    channels_last_on_cpu: bool = True

    def __init__(self, width: float = 1.0):
        super().__init__()
        if isinstance(width, bool) or not isinstance(width, (int, float)) or not (
                math.isfinite(width) and width > 0):
            raise ValueError(f"{self.ARCH} width must be a positive finite number, got {width!r}")
        self.arch = self.ARCH
        self.width = float(width)
        # Per-channel means in 0..1 units, BGR, one row per view of VIEWS (Caffe img0s_aug and
        # img1s_aug blob 2: Caffe estimates each over its own images); zero until a checkpoint
        # or compute_channel_mean sets them. Writing a 1 x 3 x 1 x 1 value (copy_, fill_) sets
        # both rows.
        self.register_buffer("mean", torch.zeros(len(VIEWS), 3, 1, 1, dtype=torch.float32))

        channels = {"img0": 3, "img1": 3}
        self._weighted: List[LayerSpec] = []
        for entry in self.LAYER_TABLE:
            if isinstance(entry, CorrelationSpec):
                self.corr = Correlation1D(entry.pad, entry.kernel_size, entry.max_displacement,
                                          entry.stride_1, entry.stride_2)
                channels[entry.top] = entry.num_output
                continue
            fan_ins = {sum(channels[blob] for blob in group) for group in entry.bottoms}
            if len(fan_ins) != 1:
                raise AssertionError(f"{entry.name}: shared applications see different channels")
            in_channels, out_channels = fan_ins.pop(), entry.out_channels(self.width)
            if entry.type == CONVOLUTION:
                module = nn.Conv2d(in_channels, out_channels, entry.kernel_size, entry.stride,
                                   entry.pad)
            else:
                module = nn.ConvTranspose2d(in_channels, out_channels, entry.kernel_size,
                                            entry.stride, entry.pad)
            if not module.weight.is_meta:  # a meta-device skeleton has no values to fill
                _msra_(module.weight)
                nn.init.zeros_(module.bias)  # bias_filler { type: "constant" } (value 0)
            if entry.bias_mult[0] == 0:
                module.bias.requires_grad_(False)  # lr_mult 0: frozen at zero
            setattr(self, entry.name, module)
            self._weighted.append(entry)
            for top in entry.tops:
                channels[top] = out_channels
        self._plan = self._execution_plan()

    # -- structure ---------------------------------------------------------------------------
    def caffe_layers(self) -> List[Tuple[str, str, nn.Module]]:
        """``(caffe_name, caffe_type, module)`` of every weighted layer, in prototxt order."""
        return [(spec.name, spec.type, getattr(self, spec.name)) for spec in self._weighted]

    @classmethod
    def layer_spec(cls, name: str) -> TableEntry:
        for entry in cls.LAYER_TABLE:
            if entry.name == name:
                return entry
        raise KeyError(f"{cls.ARCH} has no Caffe layer {name!r}")

    def _execution_plan(self):
        """(entry, blobs to drop after it) per table row: a blob is released after its last
        reader, so the eval forward keeps only live feature maps (as Caffe's memory reuse)."""
        last_use: Dict[str, int] = {}
        for index, entry in enumerate(self.LAYER_TABLE):
            groups = entry.bottoms if isinstance(entry, LayerSpec) else (entry.bottoms,)
            for group in groups:
                for blob in group:
                    last_use[blob] = index
        keep = set(PREDICTIONS)
        plan = []
        for index, entry in enumerate(self.LAYER_TABLE):
            drop = tuple(blob for blob, last in last_use.items()
                         if last == index and blob not in keep)
            plan.append((entry, drop))
        return tuple(plan)

    # -- forward -----------------------------------------------------------------------------
    def preprocess(self, bgr: torch.Tensor, view: Optional[str] = None) -> torch.Tensor:
        """``bgr x 1/255 - mean[view]`` for B x 3 x H x W BGR float images in 0..255; ``view``
        is "left" (img0s_aug's mean) or "right" (img1s_aug's). Without ``view`` the two means
        must be equal (every model trained here): the image's view is then irrelevant."""
        if view is None:
            if not torch.equal(self.mean[0], self.mean[1]):
                raise ValueError(f"{self.arch} has two different means (left {self._mean_list(0)}, "
                                 f"right {self._mean_list(1)}): call preprocess(image, 'left') "
                                 "or preprocess(image, 'right')")
            return preprocess(bgr, self.mean[0])
        if view not in VIEWS:
            raise ValueError(f"preprocess view must be one of {VIEWS}, got {view!r}")
        return preprocess(bgr, self.mean[VIEWS.index(view)])

    def _mean_list(self, row: int) -> List[float]:
        return [round(float(value), 6) for value in self.mean[row].reshape(-1).tolist()]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # A state_dict from before the two means (one 1 x 3 x 1 x 1 mean): it is both views'.
        key = prefix + "mean"
        mean = state_dict.get(key)
        if isinstance(mean, torch.Tensor) and mean.numel() == 3:
            state_dict[key] = mean.reshape(1, 3, 1, 1).expand(self.mean.shape).clone()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _check_inputs(self, img0: torch.Tensor, img1: torch.Tensor) -> None:
        for label, image in (("img0", img0), ("img1", img1)):
            if not isinstance(image, torch.Tensor):
                raise TypeError(f"{self.arch}.forward: {label} is a {type(image).__name__}, "
                                "expected a torch.Tensor")
            if image.dim() != 4 or image.shape[1] != 3:
                raise ValueError(f"{self.arch}.forward: {label} must be B x 3 x H x W, got "
                                 f"{tuple(image.shape)}")
        if img0.shape != img1.shape:
            raise ValueError(f"{self.arch}.forward: img0 {tuple(img0.shape)} and img1 "
                             f"{tuple(img1.shape)} must have the same shape")
        height, width = img0.shape[2:]
        if height == 0 or width == 0 or height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
            raise ValueError(
                f"{self.arch}.forward: input size {height} x {width} (H x W) must be a positive "
                f"multiple of {INPUT_MULTIPLE}; resize it to "
                f"{-(-height // INPUT_MULTIPLE) * INPUT_MULTIPLE} x "
                f"{-(-width // INPUT_MULTIPLE) * INPUT_MULTIPLE} first (zole.inference.predict "
                "does)")

    def _run_layer(self, entry: LayerSpec, blobs: Dict[str, torch.Tensor],
                   stacks: Dict[Tuple[str, ...], torch.Tensor]) -> None:
        module = getattr(self, entry.name)
        # Shared weights (conv1/conv2 on both views): in PyTorch one call on the stacked batch
        # is faster than two and is exactly Caffe's semantics of one layer with two bottoms. A
        # stack that an earlier shared layer made (conv1's output for conv2) is read as it is:
        # stacking its two halves again would copy it.
        views = tuple(group[0] for group in entry.bottoms)
        shared = len(views) > 1 and all(len(group) == 1 for group in entry.bottoms)
        if shared and torch.onnx.is_in_onnx_export():
            # In the ONNX graph one Conv per view on the one weight: onnxruntime runs a
            # convolution in its blocked NCHWc layout, and the batch Slice that splits a stacked
            # output back into the views would force it back to NCHW first. Per view the float32
            # export of the shipped width runs 6-9% faster, width 1.0 1-3% (docs/int8.md).
            for top, view in zip(entry.tops, views):
                blobs[top] = _activated(entry, module(blobs[view]))
            return
        if shared and views in stacks:
            x = stacks[views]
        else:
            inputs = [blobs[g[0]] if len(g) == 1 else torch.cat([blobs[b] for b in g], 1)
                      for g in entry.bottoms]
            x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, 0)
        if self.channels_last_on_cpu and x.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)  # no-op once NHWC
        y = _activated(entry, module(x))
        if len(entry.tops) == 1:
            blobs[entry.tops[0]] = y
            return
        stacks[tuple(entry.tops)] = y
        for top, output in zip(entry.tops, y.chunk(len(entry.tops), 0)):
            blobs[top] = output

    def forward_blobs(self, img0: torch.Tensor, img1: torch.Tensor,
                      keep_all: bool = True) -> Dict[str, torch.Tensor]:
        """Run the table on preprocessed inputs; return the blobs by Caffe name (all of them with
        ``keep_all``, else the six predictions)."""
        self._check_inputs(img0, img1)
        blobs: Dict[str, torch.Tensor] = {"img0": img0, "img1": img1}
        stacks: Dict[Tuple[str, ...], torch.Tensor] = {}
        for entry, drop in self._plan:
            if isinstance(entry, CorrelationSpec):
                blobs[entry.top] = self.corr(blobs[entry.bottoms[0]], blobs[entry.bottoms[1]])
            else:
                self._run_layer(entry, blobs, stacks)
            if not keep_all:
                for blob in drop:
                    del blobs[blob]
                for views in [views for views in stacks if set(views) & set(drop)]:
                    del stacks[views]
        return blobs

    def forward(self, img0: torch.Tensor, img1: torch.Tensor
                ) -> Union[torch.Tensor, Tuple[torch.Tensor, ...]]:
        """img0, img1: B x 3 x H x W preprocessed (``preprocess``), H and W multiples of 64.

        Training mode: the six predictions (predict_flow6 .. predict_flow1, B x 1 x H/64 x W/64
        .. B x 1 x H/2 x W/2). Eval mode: predict_flow1. Values are Caffe's NEGATIVE disparity
        in pixels of the input, no activation (the train net's NegReLU belongs to the loss).
        """
        blobs = self.forward_blobs(img0, img1, keep_all=False)
        if self.training:
            return tuple(blobs[name] for name in PREDICTIONS)
        return blobs[PREDICTIONS[-1]]

    def extra_repr(self) -> str:
        return f"width={self.width}"


class DispNetC(_DispNet):
    """DispNetCorr1D of the release: shared conv1/conv2, Correlation1D ``corr``, ``conv_redir``."""

    ARCH = "DispNetC"
    LAYER_TABLE = _DISPNETC_TABLE


class DispNetS(_DispNet):
    """DispNet (no correlation) of the release: one encoder on the 6-channel [img0, img1]."""

    ARCH = "DispNetS"
    LAYER_TABLE = _DISPNETS_TABLE


ARCHITECTURES = {cls.ARCH: cls for cls in (DispNetC, DispNetS)}


def build_model(arch: str, width: float = 1.0) -> _DispNet:
    """``DispNetC(width)`` or ``DispNetS(width)`` by name."""
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; known: {', '.join(ARCHITECTURES)}")
    return ARCHITECTURES[arch](width=width)
