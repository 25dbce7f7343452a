"""Correlation1D: Caffe's horizontal correlation layer of DispNetC (Mayer et al., CVPR 2016).

Blobs (Caffe ``correlation_layer1d``; zero padding in width only)::

    bottom[0] left   B x C x H x W
    bottom[1] right  B x C x H x W
    top[0]    out    B x (2R + 1) x H' x W',   R = max_displacement // stride_2

    kernel_radius  kr = (kernel_size - 1) // 2
    W' = ceil((W + 2 pad - 2 (max_displacement + kr)) / stride_1)
    H' = ceil((H - 2 kr) / stride_1)

Forward, with ``Lp``/``Rp`` the inputs zero-padded by ``pad`` in width, the output pixel
``(y, x)`` reading the k x k patch whose top-left corner is ``(y1, x1) = (y stride_1,
x stride_1 + max_displacement)`` in padded coordinates, and ``s_c = (c - R) stride_2``::

    out[c, y, x] = 1 / (k^2 C) * sum_{ch, j < k, i < k} Lp[ch, y1 + j, x1 + i] * Rp[ch, y1 + j, x1 + i + s_c]

Channel ``R`` is zero shift; channel 0 compares left x with right x - max_displacement.

Gradients (``g`` the incoming gradient, ``P_s`` the k = 1 product map of shift ``s``)::

    dL[ch, y, x] = 1 / (k^2 C) * sum_c sum_{patches covering (y, x)} g[c, ...] * Rp[ch, y, x + s_c]
    dR[ch, y, x] = 1 / (k^2 C) * sum_c sum_{patches covering (y, x - s_c)} g[c, ...] * Lp[ch, y, x - s_c]

The fast formulation computes, per image row, matrix products of the left features against
a window of the right features and reads the band of the 2R + 1 wanted shifts out of them.
Eagerly it works per block of 64 left columns (``_unit_correlation``: strided views handed to
BLAS as they are, the zero padding never materialised, channels-last blobs - DispNetC's
layout on CPU - kept channels-last); the backward writes the incoming gradient into the band
of a zero matrix and uses two more products per block. While tracing (ONNX export,
torch.jit, torch.compile) it is one MatMul per row of the whole matrix and a "skew" reshape
(``_traceable_correlation``), every size read from the traced shapes, so an exported graph
runs at any input size with a few large standard ops (MatMul, Pad, Reshape, Slice) rather
than 81 slice/multiply/reduce chains; only the channel count, which the weights fix, is a
constant (the division by it a Div by a number, which the int8 export folds into a scale). ``correlation1d_reference`` is the plain loop over
displacements that the tests compare against.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Correlation1D", "correlation1d", "correlation1d_reference", "Correlation1DFunction"]


@dataclass(frozen=True)
class _Geometry:
    """Index bookkeeping shared by forward, backward and reference."""

    pad: int
    kernel_size: int
    max_displacement: int
    stride_1: int
    stride_2: int
    height: int
    width: int

    @property
    def kernel_radius(self) -> int:
        return (self.kernel_size - 1) // 2

    @property
    def grid_radius(self) -> int:  # R, Caffe's neighborhood_grid_radius
        return self.max_displacement // self.stride_2

    @property
    def channels_out(self) -> int:
        return 2 * self.grid_radius + 1

    @property
    def reach(self) -> int:  # D: the largest shift actually used, R * stride_2
        return self.grid_radius * self.stride_2

    @property
    def out_height(self) -> int:
        return -(-(self.height - 2 * self.kernel_radius) // self.stride_1)

    @property
    def out_width(self) -> int:
        span = self.width + 2 * self.pad - 2 * (self.max_displacement + self.kernel_radius)
        return -(-span // self.stride_1)

    @property
    def left_columns(self) -> int:
        """Number of padded left columns the patches read: (W' - 1) stride_1 + k."""
        return (self.out_width - 1) * self.stride_1 + self.kernel_size

    @property
    def left_start(self) -> int:
        """First padded left column read (Caffe's x1 of output 0)."""
        return self.max_displacement


def _check_parameters(pad: int, kernel_size: int, max_displacement: int, stride_1: int,
                      stride_2: int) -> None:
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"Correlation1D kernel_size must be odd and >= 1, got {kernel_size}")
    if stride_1 < 1 or stride_2 < 1 or pad < 0 or max_displacement < 0:
        raise ValueError(f"Correlation1D needs stride_1, stride_2 >= 1 and pad, max_displacement >= 0, got "
                         f"stride_1={stride_1} stride_2={stride_2} pad={pad} max_displacement={max_displacement}")


def _geometry(left: torch.Tensor, right: torch.Tensor, pad: int, kernel_size: int,
              max_displacement: int, stride_1: int, stride_2: int) -> _Geometry:
    if left.dim() != 4 or right.dim() != 4:
        raise ValueError(f"Correlation1D expects two B x C x H x W blobs, got {tuple(left.shape)} "
                         f"and {tuple(right.shape)}")
    if left.shape != right.shape:
        raise ValueError(f"Correlation1D inputs must have the same dimension, got {tuple(left.shape)} "
                         f"and {tuple(right.shape)}")
    if left.dtype != right.dtype or left.device != right.device:
        raise ValueError(f"Correlation1D inputs must share dtype and device, got {left.dtype}/{left.device} "
                         f"and {right.dtype}/{right.device}")
    _check_parameters(pad, kernel_size, max_displacement, stride_1, stride_2)
    geo = _Geometry(pad, kernel_size, max_displacement, stride_1, stride_2,
                    int(left.shape[2]), int(left.shape[3]))
    if geo.out_width < 1 or geo.out_height < 1:
        raise ValueError(f"Correlation1D output would be empty for input {tuple(left.shape)} with pad={pad}, "
                         f"kernel_size={kernel_size}, max_displacement={max_displacement}")
    return geo


def _exporting() -> bool:
    """True while tracing for ONNX / torch.export, where only the skew formulation is used."""
    return torch.onnx.is_in_onnx_export() or torch.jit.is_tracing() or torch.compiler.is_compiling()


def _columns(x: torch.Tensor, start: int, stop: int) -> torch.Tensor:
    """Columns [start, stop) of x in unpadded coordinates, zeros outside [0, W) (Caffe's padding).

    A view where no padding column is needed; otherwise a new blob in x's memory format with
    only the padding columns zeroed (F.pad would write channels-last blobs in another format).
    """
    w = x.shape[-1]
    before, after = max(0, -start), max(0, stop - w)
    x = x[..., max(0, start):min(w, stop)]
    if not (before or after):
        return x
    out = torch.empty((*x.shape[:-1], before + x.shape[-1] + after), dtype=x.dtype,
                      device=x.device, memory_format=_memory_format(x))
    out[..., :before].zero_()
    out[..., before:before + x.shape[-1]].copy_(x)
    out[..., before + x.shape[-1]:].zero_()
    return out


def _read_left(left: torch.Tensor, geo: _Geometry) -> torch.Tensor:
    """The n left columns the patches read, zero-padded as Caffe pads (a view, no copy, where
    no padding column is needed: always for DispNetC, whose pad equals max_displacement)."""
    x0 = geo.left_start - geo.pad
    return _columns(left, x0, x0 + geo.left_columns)


def _right_start(geo: _Geometry) -> int:
    """Right column of padded window column 0: window column u of read left column p's
    shifts is right column p + u + ``_right_start``, u in [0, 2D]."""
    return geo.left_start - geo.pad - geo.reach


# Eager path: per image and per block of _BLOCK read left columns, one batched matrix product
# over the rows against the right window the block can reach (_BLOCK + 2D columns instead of
# n + 2D: half the multiply-adds of the DispNetC case). The operands are strided views of the
# blobs that BLAS takes as they are; the part of a window outside the right blob (Caffe's
# zero padding) is never materialised: those product columns are zeroed instead. The band is
# read with a strided view, so the only copy is the output itself.
_BLOCK = 64


def _blocks(n: int, d: int, start: int, width: int):
    """(j, e, lo, hi) per block [j, e) of read left columns: window columns [lo, hi) of its
    e - j + 2D lie inside the right blob (right columns j + start + lo .. j + start + hi)."""
    for j in range(0, n, _BLOCK):
        e = min(n, j + _BLOCK)
        lo = max(0, -(j + start))
        hi = min(e - j + 2 * d, width - (j + start))
        yield j, e, lo, max(lo, hi)


def _skew_band(m: torch.Tensor, width: int) -> torch.Tensor:
    """band[N, i, t] = m[N, i, i + t] for t < width, by the skew reshape (export path).

    m is N x n x (n + width - 1). Flattening and padding each row to length n + width makes
    element (i, i + t) land in column t: Pad, Reshape and Slice only.
    """
    n_rows, n, cols = m.shape
    flat = F.pad(m.reshape(n_rows, n * cols), (0, n))
    return flat.reshape(n_rows, n, cols + 1)[:, :, :width]


def _band_view(m: torch.Tensor, width: int) -> torch.Tensor:
    """The same band as a strided view of a contiguous m (eager path)."""
    n_rows, n, cols = m.shape
    return m.as_strided((n_rows, n, width), (n * cols, cols + 1, 1), m.storage_offset())


def _channels_last(x: torch.Tensor) -> bool:
    """True for a channels-last blob (C the innermost dimension), as DispNetC runs on CPU."""
    return x.dim() == 4 and x.shape[1] > 1 and x.stride(1) == 1


def _memory_format(x: torch.Tensor):
    return torch.channels_last if _channels_last(x) else torch.contiguous_format


def _unit_correlation(lp: torch.Tensor, right: torch.Tensor, geo: _Geometry) -> torch.Tensor:
    """k = 1 products of every used shift, B x (2R+1) x H x n over the n read left columns
    ``lp`` (``_read_left``) against the right blob, normalised by C (the 1/k^2 follows in
    the box filter). Channels-last blobs (DispNetC on CPU) give a channels-last result:
    every row is an n x C matrix as stored and the band is written along the shifts."""
    b, c, h, n = lp.shape
    d, start, width = geo.reach, _right_start(geo), right.shape[-1]
    channels_last = _channels_last(lp)
    out = lp.new_empty((b, h, n, 2 * d + 1) if channels_last else (b, 2 * d + 1, h, n))
    buffers = {}  # one product matrix per block width, reused: fresh pages cost as much as BLAS
    for i in range(b):
        rows_l = lp[i].permute(1, 2, 0)  # H x n x C
        rows_r = right[i].permute(1, 2, 0) if channels_last else right[i].permute(1, 0, 2)
        for j, e, lo, hi in _blocks(n, d, start, width):
            if e - j not in buffers:
                buffers[e - j] = lp.new_empty(h, e - j, e - j + 2 * d)
            m = buffers[e - j]  # H x w x (w + 2D)
            m[:, :, :lo].zero_()
            m[:, :, hi:].zero_()
            if hi > lo:
                c0, c1 = j + start + lo, j + start + hi
                window = rows_r[:, c0:c1].transpose(1, 2) if channels_last else rows_r[:, :, c0:c1]
                torch.bmm(rows_l[:, j:e], window, out=m[:, :, lo:hi])
            band = _band_view(m, 2 * d + 1)
            if channels_last:
                torch.mul(band, 1.0 / c, out=out[i, :, j:e])
            else:
                torch.mul(band.permute(2, 0, 1), 1.0 / c, out=out[i, :, :, j:e])
    if channels_last:
        out = out.permute(0, 3, 1, 2)
    return out[:, :: geo.stride_2] if geo.stride_2 > 1 else out


def _box_filter(products: torch.Tensor, k: int, s: int) -> torch.Tensor:
    """Mean over the k x k patch and stride_1 (= s) subsampling."""
    if k > 1:
        return F.avg_pool2d(products, k, s)
    if s > 1:
        return products[:, :, ::s, ::s]
    return products


def _pad_or_crop_width(x: torch.Tensor, amount: int) -> torch.Tensor:
    """Zero-pad ``amount`` columns on both sides (amount >= 0) or drop ``-amount`` (< 0)."""
    if amount > 0:
        return F.pad(x, (amount, amount))
    if amount < 0:
        return x[..., -amount:amount]
    return x


def _traceable_correlation(left: torch.Tensor, right: torch.Tensor, pad: int, kernel_size: int,
                           max_displacement: int, stride_1: int, stride_2: int) -> torch.Tensor:
    """The export formulation, valid at any input size: every size comes from the traced
    tensor shapes (never ``int()``), so an ONNX graph traced at one size runs at all sizes.
    The one exception is the channel count C of the final division, fixed by the weights
    that make the blobs: a constant there lets ``zole.onnx.quantize.integer_data_movement``
    fold the division into the int8 tensor's scale.

    With e = pad - max_displacement, the patches read the left columns [-e, W + e) (the
    eager path's n = (W' - 1) stride_1 + k of them, plus at most stride_1 - 1 more that the
    box filter's stride then skips) and the shifts reach right columns [-e - D, W + e + D)::

        lp   B x C x H x n          n = W + 2e, zero-padded (or cropped) left
        rp   B x C x H x (n + 2D)   the right columns any shift reaches
        m    (B H) x n x (n + 2D)   one MatMul: m[r, i, j] = sum_ch lp[ch, i] rp[ch, j]
        band (B H) x n x (2D + 1)   band[r, i, t] = m[r, i, i + t]  (Pad, Reshape, Slice)
        out  box filter (AveragePool k, stride stride_1) of band[..., ::stride_2] / C
    """
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(f"Correlation1D expects two B x C x H x W blobs of one shape, got "
                         f"{tuple(left.shape)} and {tuple(right.shape)}")
    d = (max_displacement // stride_2) * stride_2
    extra = pad - max_displacement
    lp, rp = _pad_or_crop_width(left, extra), _pad_or_crop_width(right, extra + d)
    b, c, h, n = lp.shape
    rows_l = lp.permute(0, 2, 3, 1).reshape(b * h, n, c)
    rows_r = rp.permute(0, 2, 1, 3).reshape(b * h, c, n + 2 * d)
    band = _skew_band(torch.matmul(rows_l, rows_r), 2 * d + 1)
    if stride_2 > 1:
        band = band[:, :, ::stride_2]
    products = band.reshape(b, h, n, -1).permute(0, 3, 1, 2) / _fixed_size(c)
    return _box_filter(products, kernel_size, stride_1)


def _fixed_size(size) -> int:
    """A traced size that no input size changes (the channels, which the weights fix) as a
    constant of the trace; the tracer's warning that the constant will not follow the input is
    right for every other size, not for this one."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        return int(size)


def correlation1d(left: torch.Tensor, right: torch.Tensor, pad: int = 40, kernel_size: int = 1,
                  max_displacement: int = 40, stride_1: int = 1, stride_2: int = 1) -> torch.Tensor:
    """Functional forward of Correlation1D (no autograd Function: used for export and inference).

    While tracing (ONNX export, torch.jit.trace, torch.compile) it is the shape-generic skew
    formulation of ``_traceable_correlation``: one MatMul, a Pad, Reshapes and Slices."""
    if _exporting():
        _check_parameters(pad, kernel_size, max_displacement, stride_1, stride_2)
        return _traceable_correlation(left, right, pad, kernel_size, max_displacement, stride_1,
                                      stride_2)
    geo = _geometry(left, right, pad, kernel_size, max_displacement, stride_1, stride_2)
    out = _box_filter(_unit_correlation(_read_left(left, geo), right, geo), kernel_size, stride_1)
    return out.contiguous(memory_format=_memory_format(left))


class Correlation1DFunction(torch.autograd.Function):
    """Correlation1D with the backward written out (three matrix products in all)."""

    @staticmethod
    def forward(ctx, left, right, pad, kernel_size, max_displacement, stride_1, stride_2):
        geo = _geometry(left, right, pad, kernel_size, max_displacement, stride_1, stride_2)
        lp = _read_left(left, geo)
        ctx.geo, ctx.input_width = geo, left.shape[-1]
        ctx.save_for_backward(lp, right)
        products = _unit_correlation(lp, right, geo)
        return _box_filter(products, kernel_size, stride_1).contiguous(memory_format=_memory_format(left))

    @staticmethod
    def backward(ctx, grad_out):
        lp, right = ctx.saved_tensors
        geo: _Geometry = ctx.geo
        b, c, h, n = lp.shape
        k, s, d = geo.kernel_size, geo.stride_1, geo.reach
        grad_out = grad_out.contiguous(memory_format=_memory_format(lp))

        # Back through the box filter: every product map pixel receives the gradient of each
        # output whose patch covers it, times 1/k^2 (transpose of avg_pool2d / subsampling).
        hp = (geo.out_height - 1) * s + k
        if k > 1 or s > 1:
            co = geo.channels_out
            ones = grad_out.new_full((co, 1, k, k), 1.0 / (k * k))
            grad_prod = F.conv_transpose2d(grad_out, ones, stride=s, groups=co)
        else:
            grad_prod = grad_out
        if hp < h:  # rows below the last patch get no gradient
            grad_prod = F.pad(grad_prod, (0, 0, 0, h - hp))
        if geo.stride_2 > 1:
            full = grad_prod.new_zeros(b, 2 * d + 1, h, n)
            full[:, :: geo.stride_2] = grad_prod
            grad_prod = full

        # Back through the products, block by block as in the forward: the band of the
        # incoming gradient (times 1/C) goes into a zero H x w x (w + 2D) matrix G (the
        # transpose of reading it; off the band G stays zero, so one buffer serves every
        # block), then dL = G R and dR += G^T L over the window columns inside the right
        # blob, the overlapping windows accumulating.
        x0 = geo.left_start - geo.pad
        grad_lp, grad_right = _products_backward(lp, right, grad_prod, geo)
        return _uncolumns(grad_lp, ctx.input_width, x0), grad_right, None, None, None, None, None


def _products_backward(lp, right, grad_prod, geo: _Geometry):
    """Gradients of ``_unit_correlation`` (before the stride_2 subsampling) for the incoming
    B x (2D+1) x H x n ``grad_prod``: (grad of lp, grad of right), in the blobs' layout."""
    b, c, h, n = lp.shape
    d, start, width = geo.reach, _right_start(geo), right.shape[-1]
    channels_last = _channels_last(lp)
    if channels_last:
        grad_l, grad_r = lp.new_empty(b, h, n, c), lp.new_zeros(b, h, width, c)
    else:
        grad_l, grad_r = lp.new_empty(b, c, h, n), lp.new_zeros(b, c, h, width)
    incoming = grad_prod.permute(0, 2, 3, 1)  # B x H x n x (2D + 1), a view in either layout
    buffers = {}
    for i in range(b):
        if channels_last:  # rows stored as n x C: dL = G R, dR += G^T L
            rows_l, rows_r = lp[i].permute(1, 2, 0), right[i].permute(1, 2, 0)
            out_l, out_r = grad_l[i], grad_r[i]
        else:              # rows stored as C x n: dL^T = R^T G^T, dR^T += L^T G
            rows_l, rows_r = lp[i].permute(1, 0, 2), right[i].permute(1, 0, 2)
            out_l, out_r = grad_l[i].permute(1, 0, 2), grad_r[i].permute(1, 0, 2)
        for j, e, lo, hi in _blocks(n, d, start, width):
            if e - j not in buffers:
                buffers[e - j] = lp.new_zeros(h, e - j, e - j + 2 * d)
            g = buffers[e - j]
            torch.mul(incoming[i, :, j:e], 1.0 / c, out=_band_view(g, 2 * d + 1))
            inside = g[:, :, lo:hi]
            c0, c1 = j + start + lo, j + start + hi
            if channels_last:
                if hi > lo:
                    torch.bmm(inside, rows_r[:, c0:c1], out=out_l[:, j:e])
                    out_r[:, c0:c1].baddbmm_(inside.transpose(1, 2), rows_l[:, j:e])
                else:
                    out_l[:, j:e].zero_()
            else:
                if hi > lo:
                    out_l[:, :, j:e].copy_(torch.bmm(rows_r[:, :, c0:c1], inside.transpose(1, 2)))
                    out_r[:, :, c0:c1].baddbmm_(rows_l[:, :, j:e], inside)
                else:
                    out_l[:, :, j:e].zero_()
    if channels_last:
        return grad_l.permute(0, 3, 1, 2), grad_r.permute(0, 3, 1, 2)
    return grad_l, grad_r


def _uncolumns(grad: torch.Tensor, w: int, start: int) -> torch.Tensor:
    """Transpose of ``_columns``: gradients of columns [start, start + n) back onto the W
    columns of the blob, dropping those of the zero padding (in the blob's memory format)."""
    n = grad.shape[-1]
    fmt = _memory_format(grad)
    lo, hi = max(0, start), min(w, start + n)
    grad = grad[..., lo - start: hi - start]
    if lo or w - hi:
        grad = F.pad(grad, (lo, w - hi))
    return grad.contiguous(memory_format=fmt)


def correlation1d_reference(left: torch.Tensor, right: torch.Tensor, pad: int = 40, kernel_size: int = 1,
                            max_displacement: int = 40, stride_1: int = 1, stride_2: int = 1) -> torch.Tensor:
    """Slow, obviously-correct Correlation1D: a loop over displacements and patch offsets,
    written straight from Caffe's kernel (padded coordinates, patch top-left at x1, y1)."""
    geo = _geometry(left, right, pad, kernel_size, max_displacement, stride_1, stride_2)
    b, c, h, w = left.shape
    lp = F.pad(left, (pad, pad))
    rp = F.pad(right, (pad, pad))
    ho, wo, k = geo.out_height, geo.out_width, kernel_size
    out = left.new_zeros(b, geo.channels_out, ho, wo)
    for ch_out in range(geo.channels_out):
        shift = (ch_out - geo.grid_radius) * stride_2
        acc = left.new_zeros(b, ho, wo)
        for j in range(k):
            for i in range(k):
                ys = slice(j, j + (ho - 1) * stride_1 + 1, stride_1)
                x1 = max_displacement + i
                xs_l = slice(x1, x1 + (wo - 1) * stride_1 + 1, stride_1)
                xs_r = slice(x1 + shift, x1 + shift + (wo - 1) * stride_1 + 1, stride_1)
                acc = acc + (lp[:, :, ys, xs_l] * rp[:, :, ys, xs_r]).sum(1)
        out[:, ch_out] = acc / (k * k * c)
    return out


class Correlation1D(nn.Module):
    """Caffe ``Correlation1D`` layer; parameters keep their prototxt names.

    DispNetC's ``corr`` uses pad 40, kernel_size 1, max_displacement 40, stride_1 1, stride_2 1,
    giving 81 channels at conv2's resolution (1/4 of the input).
    """

    def __init__(self, pad: int = 40, kernel_size: int = 1, max_displacement: int = 40,
                 stride_1: int = 1, stride_2: int = 1):
        super().__init__()
        self.pad = pad
        self.kernel_size = kernel_size
        self.max_displacement = max_displacement
        self.stride_1 = stride_1
        self.stride_2 = stride_2

    @property
    def out_channels(self) -> int:
        return 2 * (self.max_displacement // self.stride_2) + 1

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        args = (self.pad, self.kernel_size, self.max_displacement, self.stride_1, self.stride_2)
        if torch.onnx.is_in_onnx_export() or not torch.is_grad_enabled() or not (
                left.requires_grad or right.requires_grad):
            return correlation1d(left, right, *args)
        return Correlation1DFunction.apply(left, right, *args)

    def extra_repr(self) -> str:
        return (f"pad={self.pad}, kernel_size={self.kernel_size}, max_displacement={self.max_displacement}, "
                f"stride_1={self.stride_1}, stride_2={self.stride_2}")
