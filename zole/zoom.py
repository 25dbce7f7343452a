"""The zoom of the paper (eq. 1) and Caffe's Resample it is made of: one operator for every
predictor, PyTorch or the torch-free runtime.

A *predictor* maps a batch of pairs to their disparity::

    predict(left, right) -> disparity
        left, right   float N x 3 x H x W, BGR, 0..255: torch tensors, or numpy arrays (the
                      torch-free runtime, ``zole.onnx_runtime``)
        disparity     N x 1 x H x W, POSITIVE left-view disparity in pixels of the input

The networks (``zole.inference.predict_tensor``, ``zole.evaluation.model_predictor``), the
ONNX runtime (``StereoSession``) and the classical matchers (``zole.baselines``) all are one.
``rescaled(predict, zoom=r, resolution=(H', W') or scale=s)`` is the same predictor fed the
pair at another scale, its disparity brought back to H x W and to the input's pixels::

    zoom r (eq. 1)   D' = (1 / r) down_r(S(up_r(P)))       up_r: to round(r H) x round(r W)
    resolution       D' = (W / W') back(S_r(resample(P, H' x W')))    (paper: phones at 1024^2)
    scale s          the resolution round(s H) x round(s W) of each batch (1024 / 768 = 4/3)

where ``S_r`` is the predictor at zoom r (the zoom applies to the pair at the resolution) and
``down_r``, ``back`` resize to H x W. r = 1 without a resolution is the predictor itself.

``resample`` is Caffe's Resample layer (type LINEAR, antialias: true, as in every Resample of
the release), for torch tensors and numpy arrays alike. Caffe samples input x_in =
(x_out + 0.5) f - 0.5 with f = in / out and normalised triangle weights, clipped at the
border; that is PyTorch's bilinear ``align_corners=False`` when enlarging (the deploy net's
resize to multiples of 64, ``up_r``), and its ``antialias=True`` triangle of width f when
shrinking (``down_r`` for r > 1). Two Caffe quirks are not copied: its y offset uses f_x and
its x offset f_y (the same when the aspect ratio is kept, a shift below 0.01 px at
500 x 741 -> 512 x 768), and when one axis shrinks while the other grows Caffe also narrows the
growing axis' triangle. The numpy version computes PyTorch's taps and weights bit for bit
(``_bilinear_taps``, ``_antialias_taps``, as ATen's ``UpSampleKernel.cpp``) and sums them in
float32 in the order of its CPU kernels (``_resample_axis``): its values are PyTorch's, bit
for bit at the zooms of eq. (1), elsewhere at worst a float rounding apart (see
``_resample_numpy``).

Only numpy here: the torch-free runtime imports this module. Torch tensors are resampled by
PyTorch, imported when one is given (it then is installed and loaded).
"""
from __future__ import annotations

import math
import sys
from typing import Callable, Optional, Tuple

import numpy as np

from zole.cli import UserError

__all__ = ["check_zoom", "zoomed_size", "seen_size", "resample", "rescaled"]

Size = Tuple[int, int]
_F32 = np.float32


def _check_ratio(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise UserError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def check_zoom(zoom) -> float:
    """The zoom ratio r as a float; ``UserError`` unless a positive finite number."""
    return _check_ratio(zoom, "zoom")


def _check_resolution(resolution) -> Optional[Size]:
    if resolution is None:
        return None
    if (not isinstance(resolution, (tuple, list)) or len(resolution) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1
                   for v in resolution)):
        raise UserError(f"resolution must be two positive ints (H, W), got {resolution!r}")
    return int(resolution[0]), int(resolution[1])


def zoomed_size(height: int, width: int, zoom: float) -> Size:
    """round(r H) x round(r W): what ``up_r`` of eq. (1) makes of an H x W pair."""
    return max(1, round(zoom * height)), max(1, round(zoom * width))


def seen_size(height: int, width: int, zoom: float = 1.0, resolution: Optional[Size] = None,
              scale: float = 1.0) -> Size:
    """The size at which ``rescaled(..., zoom, resolution, scale)`` feeds an H x W pair to the
    predictor (arguments as checked by ``rescaled``)."""
    if resolution is None and scale != 1.0:
        resolution = zoomed_size(height, width, scale)
    if resolution is not None:
        height, width = resolution
    return zoomed_size(height, width, zoom) if zoom != 1.0 else (height, width)


# -- resample ---------------------------------------------------------------------------------
def resample(x, size: Size):
    """Caffe ``Resample`` (LINEAR, antialias) of a float ``... x H x W`` torch tensor or numpy
    array to ``size`` (H, W); ``x`` itself when it has that size already."""
    size = (int(size[0]), int(size[1]))
    torch = sys.modules.get("torch")
    is_tensor = torch is not None and isinstance(x, torch.Tensor)
    if not (is_tensor or isinstance(x, np.ndarray)):
        raise TypeError(f"resample takes a torch tensor or a numpy array, got "
                        f"{type(x).__name__}")
    if tuple(x.shape[-2:]) == size:
        return x
    return _resample_torch(x, size) if is_tensor else _resample_numpy(x, size)


def _shrinks(x, size: Size) -> bool:
    return size[0] < x.shape[-2] or size[1] < x.shape[-1]


def _resample_torch(x, size: Size):
    # Imported here, where x is a tensor (so torch is loaded): the runtime has no torch.
    import torch
    import torch.nn.functional as F

    shrinking = _shrinks(x, size)
    if not shrinking and x.device.type == "cpu" and x.dim() == 4 and x.shape[1] > 1:
        # PyTorch's channels-last bilinear kernel gives the same values 1.6x faster for BGR
        # images (measured: 2 x 3 x 256^2 -> 384^2), and DispNetC runs channels-last on CPU.
        x = x.contiguous(memory_format=torch.channels_last)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=shrinking)


def _bilinear_taps(size_in: int, size_out: int) -> Tuple[np.ndarray, np.ndarray]:
    """Indices and weights (size_out x 2) of PyTorch's bilinear, align_corners=False
    (ATen ``compute_source_index_and_lambda``: the float32 scale in/out, the source index
    computed in double and rounded to float32, clamped at 0; weights 1 - l, l)."""
    scale = _F32(size_in) / _F32(size_out)
    source = np.float64(scale) * (np.arange(size_out) + 0.5) - 0.5
    source = np.maximum(source, 0.0).astype(_F32)
    first = np.minimum(np.floor(source).astype(np.int64), size_in - 1)
    lam = np.clip(source - first.astype(_F32), _F32(0), _F32(1)).astype(_F32)
    second = first + (first < size_in - 1)
    return np.stack([first, second], axis=1), np.stack([_F32(1) - lam, lam], axis=1)


def _antialias_taps(size_in: int, size_out: int) -> Tuple[np.ndarray, np.ndarray]:
    """Indices and weights (size_out x K) of PyTorch's bilinear antialias=True (ATen
    ``_compute_weights_aa`` with the triangle filter): output i is centred at
    c = f (i + 0.5) with f = in / out; the triangle has support f when shrinking (1 when
    enlarging), covers inputs xmin .. xmin + xsize - 1 and its weights are normalised to sum
    to 1; float32 as ATen computes them, taps past xsize weigh 0."""
    scale = _F32(size_in) / _F32(size_out)
    support = scale if scale >= 1 else _F32(1)
    invscale = _F32(1.0 / np.float64(scale)) if scale >= 1 else _F32(1)
    taps = int(math.ceil(support)) * 2 + 1
    center = (np.float64(scale) * (np.arange(size_out) + 0.5)).astype(_F32)
    xmin = np.maximum(((center - support).astype(np.float64) + 0.5).astype(np.int64), 0)
    xsize = np.minimum(((center + support).astype(np.float64) + 0.5).astype(np.int64), size_in)
    xsize = np.clip(xsize - xmin, 0, taps)
    index = xmin[:, None] + np.arange(taps)
    offset = ((index.astype(_F32) - center[:, None]).astype(np.float64) + 0.5) * invscale
    weights = np.maximum(_F32(1) - np.abs(offset.astype(_F32)), _F32(0)).astype(_F32)
    weights[np.arange(taps) >= xsize[:, None]] = 0
    total = np.zeros(size_out, _F32)
    for tap in range(taps):  # in ATen's order
        total += weights[:, tap]
    weights = np.divide(weights, total[:, None], out=weights, where=total[:, None] != 0)
    return np.minimum(index, size_in - 1), weights


def _fma(x: np.ndarray, w: np.ndarray, add: np.ndarray) -> np.ndarray:
    """float32 x w + add with one rounding, as a fused multiply-add (in float64, where the
    float32 product is exact, then rounded to float32)."""
    out = x.astype(np.float64)
    out *= w
    out += add
    return out.astype(_F32)


def _resample_axis(x: np.ndarray, axis: int, taps: Tuple[np.ndarray, np.ndarray],
                   antialias: bool) -> np.ndarray:
    """sum_k w[:, k] x[index[:, k]] along ``axis``, in float32, in the order of ATen's compiled
    CPU kernels (with their fused multiply-adds): the antialias kernel sums tap by tap,
    ``out = fma(x_k, w_k, out)``; the bilinear one (``upsample_generic_Nd_kernel_impl``)
    computes ``fma(x_0, w_0, x_1 w_1)``."""
    index, weights = taps
    shape = [1] * x.ndim
    shape[axis] = -1

    def term(tap: int) -> Tuple[np.ndarray, np.ndarray]:
        return np.take(x, index[:, tap], axis=axis), weights[:, tap].reshape(shape)

    if not antialias:
        (x0, w0), (x1, w1) = term(0), term(1)
        return _fma(x0, w0, x1 * w1)
    x0, w0 = term(0)
    out = x0 * w0
    for tap in range(1, index.shape[1]):
        out = _fma(*term(tap), out)
    return out


def _resample_numpy(x: np.ndarray, size: Size) -> np.ndarray:
    """``_resample_torch`` in numpy, float32: width first, then height, as ATen's separable
    kernels; an axis whose size is kept is left as it is. Bit for bit the values of PyTorch's
    (2.x) CPU kernels where it runs its generic bilinear kernel (one channel, or more than one
    thread: images on one thread take its channels-last kernel, which sums the four corners in
    another order) and its antialias kernel up to a factor of 2 (the zooms of eq. 1; its
    compiled sum of more taps is not always fused the same way): elsewhere a float rounding
    apart."""
    if x.ndim < 2 or not (np.issubdtype(x.dtype, np.floating) or x.dtype == np.uint8):
        raise ValueError(f"resample takes a float (or uint8) ... x H x W array, got {x.dtype} "
                         f"with shape {x.shape}")
    antialias = _shrinks(x, size)
    make_taps = _antialias_taps if antialias else _bilinear_taps
    out = x.astype(_F32, copy=False)
    for axis, wanted in ((-1, size[1]), (-2, size[0])):
        if out.shape[axis] != wanted:
            out = _resample_axis(out, axis, make_taps(out.shape[axis], wanted), antialias)
    return out


# -- the operator -----------------------------------------------------------------------------
def rescaled(predict: Callable, zoom: float = 1.0, resolution: Optional[Size] = None,
             scale: float = 1.0) -> Callable:
    """``predict`` (a predictor, see the module docstring) fed at another scale: at ``zoom`` r
    (eq. 1), at an input ``resolution`` (H', W') or at a ``scale`` s of each batch's own size
    (not both), the zoom applied to the pair at the resolution. All arguments are checked here,
    once (``UserError``); ``predict`` itself when nothing changes the scale."""
    zoom = check_zoom(zoom)
    resolution = _check_resolution(resolution)
    scale = _check_ratio(scale, "scale")
    if resolution is not None and scale != 1.0:
        raise UserError(f"give a resolution {resolution} or a scale {scale:g}, not both")
    if zoom == 1.0 and resolution is None and scale == 1.0:
        return predict

    def at_zoom(left, right):
        if zoom == 1.0:
            return predict(left, right)
        height, width = left.shape[-2:]
        zoomed = zoomed_size(height, width, zoom)
        fine = predict(resample(left, zoomed), resample(right, zoomed))
        return resample(fine, (height, width)) * (1.0 / zoom)

    def at_scale(left, right):
        height, width = left.shape[-2:]
        fed = resolution if resolution is not None else zoomed_size(height, width, scale)
        disparity = at_zoom(resample(left, fed), resample(right, fed))
        # disparity in pixels of the fed width -> of the input's
        return resample(disparity, (height, width)) * (width / fed[1])

    return at_zoom if resolution is None and scale == 1.0 else at_scale
