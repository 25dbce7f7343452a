"""Downsample: Caffe's ground-truth Downsample layer of the DispNet release (Mayer et al., CVPR 2016).

The multi-scale loss of DispNetC brings the full-resolution ground truth to the size of each
prediction (1/2 ... 1/64) with this layer. It is a tent-weighted average that ignores NaN
(invalid) pixels and does NOT rescale the values: disparity stays in full-resolution pixels,
as the Caffe loss expects. Forward only (ground truth needs no gradient)::

    bottom[0] x    B x C x H_in x W_in     (NaN marks invalid pixels)
    top[0]    out  B x C x H_out x W_out,  H_out <= H_in, W_out <= W_in  (downsampling only)

For every output pixel (dx, dy), with align-corners centres and scales::

    s_x = (W_in - 1) / (W_out - 1)                 (>= 1),   c_x = dx * s_x
    s_y = (H_in - 1) / (H_out - 1)                 (>= 1),   c_y = dy * s_y
    w(x, y) = max(0, 1 - |x - c_x| / s_x) * max(0, 1 - |y - c_y| / s_y)

summed over the input pixels x = round(c_x) - ceil(s_x) ... round(c_x) + ceil(s_x) inside the
image (likewise y), which are all the pixels of non-zero weight::

    W_valid = sum w over non-NaN pixels,   W_nan = sum w over NaN pixels
    out     = sum_{non-NaN} w * x[y, x] / W_valid
    out     = NaN  if W_nan / (W_nan + W_valid) > 1/2, or if W_nan + W_valid = 0

Exactly half the weight on NaN stays valid. Ties are compared with a relative tolerance of
``_HALF_TIE_ULPS`` units of the dtype's epsilon (``_nan_fraction_exceeds_half``), so that an
exact tie in real numbers is a tie whatever order the weights were summed in; the slow
reference uses the same rule. A single output column (W_out = 1) has no spacing to derive a
scale from: it is centred, c_x = (W_in - 1) / 2, with s_x = (W_in + 1) / 2, a tent reaching
just past both borders so every input column gets a positive weight (the formula divides by zero
there). Rows likewise.

The tent weights are separable: ``_tent_matrix`` builds the H_out x H_in and W_out x W_in
weight matrices once (their entries outside the Caffe window are exactly 0) and the layer is
four matrix products, ``A_y (x with NaN set to 0) A_x^T`` and ``A_y valid A_x^T``. This is the
same sum as the window loop of ``downsample_reference``, which the tests compare against.
"""
import math
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

__all__ = ["Downsample", "downsample", "downsample_reference"]

# A NaN fraction within this many epsilons of 1/2 counts as exactly 1/2 (stays valid): tent
# weights are rationals and real ties are common (e.g. a NaN centre pixel of weight 1 between
# two valid neighbours of weight 1/2); matrix products and loops round them differently.
_HALF_TIE_ULPS = 1024


def _nan_fraction_exceeds_half(valid_weight, total_weight, dtype: torch.dtype):
    """W_nan / (W_nan + W_valid) > 1/2 beyond rounding, i.e. W_valid < W_total / 2 (1 - tol).

    Works on torch tensors and on numpy arrays alike (the reference uses numpy)."""
    tolerance = _HALF_TIE_ULPS * torch.finfo(dtype).eps
    return valid_weight < 0.5 * total_weight * (1.0 - tolerance)


def _axis(size_in: int, size_out: int) -> Tuple[float, float]:
    """(scale s, centre of output 0) along one axis; the centre of output d is c0 + d s."""
    if size_out == 1:
        return (size_in + 1) / 2.0, (size_in - 1) / 2.0
    return (size_in - 1) / (size_out - 1), 0.0


def _checked(x: torch.Tensor, height: int, width: int) -> None:
    if not isinstance(x, torch.Tensor) or x.dim() != 4:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"Downsample expects a B x C x H x W blob, got {shape}")
    if not torch.is_floating_point(x):
        raise ValueError(f"Downsample expects a floating point blob, got {x.dtype} of shape {tuple(x.shape)}")
    height, width = int(height), int(width)
    if height < 1 or width < 1:
        raise ValueError(f"Downsample output size must be positive, got {height} x {width}")
    h_in, w_in = int(x.shape[2]), int(x.shape[3])
    if height > h_in or width > w_in:
        raise ValueError(f"Downsample only downsamples: cannot bring {tuple(x.shape)} to {height} x {width} "
                         f"(upsampling)")


def _tent_matrix(size_in: int, size_out: int, dtype: torch.dtype, device) -> torch.Tensor:
    """A[d, i] = max(0, 1 - |i - c_d| / s): size_out x size_in, built in float64 then cast."""
    scale, centre0 = _axis(size_in, size_out)
    centres = centre0 + scale * torch.arange(size_out, dtype=torch.float64)
    offsets = torch.arange(size_in, dtype=torch.float64)[None, :] - centres[:, None]
    return (1.0 - offsets.abs() / scale).clamp(min=0.0).to(device=device, dtype=dtype)


def downsample(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Caffe Downsample of ``x`` (B x C x H x W, NaN = invalid) to ``height`` x ``width``.

    Forward only: computed under ``torch.no_grad()``, the output never requires grad."""
    _checked(x, height, width)
    height, width = int(height), int(width)
    h_in, w_in = int(x.shape[2]), int(x.shape[3])
    with torch.no_grad():
        a_y = _tent_matrix(h_in, height, x.dtype, x.device)
        a_x = _tent_matrix(w_in, width, x.dtype, x.device)
        # Values (NaN set to 0) and validity in one batch of products: 2 x B x C x H x W.
        stacked = x.new_empty((2,) + tuple(x.shape))
        torch.nan_to_num(x, nan=0.0, posinf=float("inf"), neginf=float("-inf"), out=stacked[0])
        stacked[1].copy_(~torch.isnan(x))
        # Contract the width first, then the height (both orders give the same sum).
        reduced = torch.matmul(a_y, torch.matmul(stacked, a_x.t()))
        value_sum, valid_weight = reduced[0], reduced[1]
        # Total weight without NaN: separable, the outer product of the row sums.
        total_weight = a_y.sum(1)[:, None] * a_x.sum(1)[None, :]
        out = value_sum / valid_weight
        invalid = _nan_fraction_exceeds_half(valid_weight, total_weight, x.dtype) | (total_weight <= 0)
        out.masked_fill_(invalid, float("nan"))
    return out.contiguous()


def downsample_reference(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Slow, obviously-correct Downsample: the loop over output pixels and the Caffe window of
    each, written straight from the formulas in the module docstring (numpy float64
    accumulation, vectorised over batch and channel only)."""
    _checked(x, height, width)
    height, width = int(height), int(width)
    src = x.detach().to(device="cpu", dtype=torch.float64).numpy()
    b, c, h_in, w_in = src.shape
    out = np.empty((b, c, height, width))
    # Restated here rather than shared with the fast path, so the tests compare two derivations.
    scale_y = (h_in - 1) / (height - 1) if height > 1 else (h_in + 1) / 2
    scale_x = (w_in - 1) / (width - 1) if width > 1 else (w_in + 1) / 2
    radius_y, radius_x = math.ceil(scale_y), math.ceil(scale_x)
    for dy in range(height):
        cy = dy * scale_y if height > 1 else (h_in - 1) / 2
        iy = math.floor(cy + 0.5)  # Caffe's round(); c >= 0, so half up
        for dx in range(width):
            cx = dx * scale_x if width > 1 else (w_in - 1) / 2
            ix = math.floor(cx + 0.5)
            value, weight_valid, weight_nan = np.zeros((b, c)), np.zeros((b, c)), np.zeros((b, c))
            for yy in range(max(0, iy - radius_y), min(h_in, iy + radius_y + 1)):
                for xx in range(max(0, ix - radius_x), min(w_in, ix + radius_x + 1)):
                    w = max(0.0, 1.0 - abs(xx - cx) / scale_x) * max(0.0, 1.0 - abs(yy - cy) / scale_y)
                    sample = src[:, :, yy, xx]
                    is_nan = np.isnan(sample)
                    weight_nan += np.where(is_nan, w, 0.0)
                    weight_valid += np.where(is_nan, 0.0, w)
                    value += np.where(is_nan, 0.0, w * np.nan_to_num(sample))
            total = weight_nan + weight_valid
            with np.errstate(invalid="ignore", divide="ignore"):
                pixel = value / weight_valid
            pixel[_nan_fraction_exceeds_half(weight_valid, total, x.dtype) | (total <= 0)] = np.nan
            out[:, :, dy, dx] = pixel
    return torch.from_numpy(out).to(device=x.device, dtype=x.dtype)


def _size_of(size: Optional[Sequence[int]], like: Optional[torch.Tensor],
             top_height: Optional[int], top_width: Optional[int]) -> Tuple[int, int]:
    if size is not None and like is not None:
        raise ValueError("Downsample takes the output size from size OR like, not both")
    if like is not None:
        if not isinstance(like, torch.Tensor) or like.dim() < 2:
            raise ValueError(f"Downsample like must be a tensor whose last two dimensions are H x W, got "
                             f"{tuple(like.shape) if isinstance(like, torch.Tensor) else type(like).__name__}")
        return int(like.shape[-2]), int(like.shape[-1])
    if size is not None:
        if len(size) != 2:
            raise ValueError(f"Downsample size must be (height, width), got {tuple(size)}")
        return int(size[0]), int(size[1])
    if top_height is None or top_width is None:
        raise ValueError("Downsample needs an output size: give size=(h, w) or like=tensor, or construct "
                         f"it with top_height and top_width (got top_height={top_height}, top_width={top_width})")
    return int(top_height), int(top_width)


class Downsample(nn.Module):
    """Caffe ``Downsample`` layer; ``top_height``/``top_width`` keep the prototxt names.

    The output size is ``size=(h, w)``, else the H x W of ``like`` (Caffe's optional second
    bottom, the prediction the ground truth is compared with), else the layer's parameters.
    Forward only: the output never requires grad.
    """

    def __init__(self, top_height: Optional[int] = None, top_width: Optional[int] = None):
        super().__init__()
        if (top_height is None) != (top_width is None):
            raise ValueError(f"Downsample needs both top_height and top_width or neither, got "
                             f"top_height={top_height}, top_width={top_width}")
        self.top_height = top_height
        self.top_width = top_width

    def forward(self, x: torch.Tensor, size: Optional[Sequence[int]] = None,
                like: Optional[torch.Tensor] = None) -> torch.Tensor:
        height, width = _size_of(size, like, self.top_height, self.top_width)
        return downsample(x, height, width)

    def extra_repr(self) -> str:
        return f"top_height={self.top_height}, top_width={self.top_width}"
