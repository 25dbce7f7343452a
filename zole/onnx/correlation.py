"""Correlation1D written for ONNX export at any input width (``ExportCorrelation1D``).

``layers.correlation1d`` already has an export path (one MatMul per image row and the "skew"
reshape), but it computes its geometry with Python ints (``int(left.shape[3])``, ``min``/``max``
of column bounds), so a TorchScript trace freezes the width of the dummy input into its
Slice/Reshape constants: an export traced at 128 x 192 fails at any other width. This module
is the same skew formulation with every size read from the traced tensor shapes, for the
parameters DispNetC uses (kernel_size 1, stride_1 1; any pad, max_displacement, stride_2).
``exportable_correlation(model)`` swaps it into a model for the duration of an export; the
tests compare it with ``layers.correlation1d_reference`` and the eager layer.

Blobs (kernel_size 1, stride_1 1; R = max_displacement // stride_2, D = R stride_2,
e = pad - max_displacement)::

    left, right   B x C x H x W
    lp            B x C x H x n          n = W + 2e: the left columns read (zero-padded by e)
    rp            B x C x H x (n + 2D)   the right columns any shift reaches
    m             (B H) x n x (n + 2D)   m[r, i, j] = sum_ch lp[ch, i] rp[ch, j] (one MatMul)
    band          (B H) x n x (2D + 1)   band[r, i, t] = m[r, i, i + t]  (Pad, Reshape, Slice)
    out           B x (2R + 1) x H x n   band[..., ::stride_2] / C

    out[c, y, x] = 1/C sum_ch lp[ch, y, x] rp[ch, y, x + D + (c - R) stride_2]
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from layers import Correlation1D

__all__ = ["ExportCorrelation1D", "exportable_correlation"]


def _pad_or_crop_width(x: torch.Tensor, amount: int) -> torch.Tensor:
    """Zero-pad ``amount`` columns on both sides (amount >= 0) or drop ``-amount`` (< 0)."""
    if amount > 0:
        return F.pad(x, (amount, amount))
    if amount < 0:
        return x[..., -amount:amount]
    return x


class ExportCorrelation1D(nn.Module):
    """Forward-only Correlation1D (kernel_size 1, stride_1 1) that traces to shape-generic ONNX:
    one MatMul, one Pad, Reshapes and Slices, whatever the input size (see the module
    docstring for the blobs)."""

    def __init__(self, pad: int, max_displacement: int, stride_2: int = 1):
        super().__init__()
        self.pad = int(pad)
        self.max_displacement = int(max_displacement)
        self.stride_2 = int(stride_2)
        if self.stride_2 < 1 or self.pad < 0 or self.max_displacement < 0:
            raise ValueError(f"ExportCorrelation1D needs stride_2 >= 1 and pad, max_displacement "
                             f">= 0, got stride_2={stride_2} pad={pad} "
                             f"max_displacement={max_displacement}")

    @classmethod
    def from_layer(cls, layer: Correlation1D) -> "ExportCorrelation1D":
        if layer.kernel_size != 1 or layer.stride_1 != 1:
            raise ValueError(f"ONNX export supports Correlation1D with kernel_size 1 and stride_1 "
                             f"1 (DispNetC's corr), got kernel_size={layer.kernel_size} "
                             f"stride_1={layer.stride_1}")
        return cls(layer.pad, layer.max_displacement, layer.stride_2)

    @property
    def reach(self) -> int:  # D: the largest shift used, R stride_2
        return (self.max_displacement // self.stride_2) * self.stride_2

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        if left.dim() != 4 or left.shape != right.shape:
            raise ValueError(f"ExportCorrelation1D expects two B x C x H x W blobs of one shape, "
                             f"got {tuple(left.shape)} and {tuple(right.shape)}")
        d = self.reach
        extra = self.pad - self.max_displacement
        lp = _pad_or_crop_width(left, extra)
        rp = _pad_or_crop_width(right, extra + d)
        # Sizes from the traced shapes (never int()): they become Shape/Gather ops in ONNX.
        b, c, h, n = lp.shape
        cols = n + 2 * d
        lrows = lp.permute(0, 2, 3, 1).reshape(b * h, n, c)
        rrows = rp.permute(0, 2, 1, 3).reshape(b * h, c, cols)
        products = torch.matmul(lrows, rrows)
        # Skew: rows of length cols padded to cols + 1 put m[i, i + t] in column t.
        flat = F.pad(products.reshape(b * h, n * cols), (0, n))
        band = flat.reshape(b * h, n, cols + 1)[:, :, : 2 * d + 1]
        if self.stride_2 > 1:
            band = band[:, :, :: self.stride_2]
        return band.reshape(b, h, n, -1).permute(0, 3, 1, 2) / c

    def extra_repr(self) -> str:
        return (f"pad={self.pad}, max_displacement={self.max_displacement}, "
                f"stride_2={self.stride_2}")


@contextmanager
def exportable_correlation(model: nn.Module) -> Iterator[nn.Module]:
    """``model`` with its ``corr`` (if any) replaced by ``ExportCorrelation1D`` inside the
    block, restored afterwards. DispNetS has no correlation and is yielded unchanged."""
    original = getattr(model, "corr", None)
    if not isinstance(original, Correlation1D):
        yield model
        return
    model.corr = ExportCorrelation1D.from_layer(original)
    try:
        yield model
    finally:
        model.corr = original
