"""GraphLaplacianLayer: the graph Laplacian regulariser of Zoom and Learn (Pang et al., CVPR 2018).

Per ``patch_size`` x ``patch_size`` patch of the full-resolution disparity s (paper Sec. 4.1, 4.2),
an epsilon-neighbourhood graph from K = 3 exemplars:

    f_left = w_left * luma(left),   f_curr = w_curr * S(P; Theta(k)),   f_fine = w_fine * D
    d_ij^2 = sum_k (f_k(i) - f_k(j))^2 + alpha * l_ij^2      (paper eq. 2; l_ij = pixel distance)
    w_ij   = exp(-d_ij^2)  if d_ij <= eps  else 0             (no self-loops)
    L      = D - A                                             (D = diag(sum_j w_ij), A = [w_ij])

eps per patch is the smallest value that gives every vertex at least ``min_degree`` edges:
eps^2 = max_i (d^2 from i to its min_degree-th nearest other vertex); ties at eps are edges.

Blobs (Caffe order)::

    bottom[0] pred  B x 1 x H x W  the network's full-resolution disparity s (the only input with a gradient)
    bottom[1] left  B x 3 x H x W  BGR in 0..255 (luma = 0.114 B + 0.587 G + 0.299 R), or B x 1 x H x W gray
    bottom[2] curr  B x 1 x H x W  the current prediction S(P; Theta(k))
    bottom[3] fine  B x 1 x H x W  the zoomed pseudo ground truth D
    top[0]    loss  scalar          (1 / n_patches) * sum_patches s^T L s

    gradient: d loss / d s = 2 L s / n_patches per patch, times top[0]'s diff; none to left/curr/fine.

Patches are non-overlapping tiles from the top-left corner; the rows and columns at the right and
bottom edges that do not fill a whole patch get no loss and a zero gradient, and a map smaller
than one patch gives a loss of 0. The paper's loss weight 1.5 is the caller's.

Three faces: ``graph_laplacian_loss`` (functional), ``GraphLaplacianFunction`` (hand-written
backward: L s is accumulated by the forward and saved) and ``GraphLaplacianLayer`` (holds the
parameters). ``backend`` picks the implementation by name, as RAFT-Stereo's
``--corr_implementation`` does; all give the same loss and gradient up to the rounding of sums
(except below 1.7e-38 per pair, docs/graph_laplacian.md) and are tested against "reference":

    "reference"  reference.py    dense L = D - A per patch in a Python loop, autograd: the definition
    "numba"      numba_cpu.py    compiled CPU loops, a few passes per vertex pair (CPU; needs numba)
    "offsets"    offsets.py      torch, one pair offset (dy, dx) at a time over all patches: many patches
    "windows"    windows.py      torch, every dx of a row offset at once: few patches
    "torch"      torch_sweeps.py whichever of offsets and windows the cost model finds cheaper per call
    "auto"       numba on CPU when numba is importable, else torch (the default)

A fast backend is a function ``sweep(tiles, patch_size, alpha_l2_table, min_degree, want_grad)``
of the 4 x N x m tiles (f_left, f_curr, f_fine, s; N patches of m = P^2 vertices) to
(sum_patches s^T L s as a float64 0-dim tensor, L s as N x m or None). How they stay exact and
fast, and what each costs: docs/graph_laplacian.md; timings: benchmarks/graph_laplacian_bench.py.
"""
import functools

import torch
from torch import nn

from . import numba_cpu, torch_sweeps
from ._common import (LUMA_BGR, alpha_l2_offsets, check_inputs, check_parameters, exemplars, from_patches,
                      to_patches, work_dtype)
from .reference import graph_laplacian_reference

BACKENDS = ("auto", "reference", "numba", "torch", "offsets", "windows")

__all__ = ["BACKENDS", "LUMA_BGR", "GraphLaplacianFunction", "GraphLaplacianLayer", "exemplars",
           "graph_laplacian_loss", "graph_laplacian_reference", "resolve_backend"]


def _check_backend(backend):
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"GraphLaplacian: backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")


def resolve_backend(backend, device):
    """The backend that ``backend`` runs on ``device``: "auto" becomes "numba" on CPU when numba
    is importable and "torch" otherwise; "numba" is refused where it cannot run."""
    _check_backend(backend)
    device = torch.device(device)
    if backend == "auto":
        return "numba" if device.type == "cpu" and numba_cpu.available() else "torch"
    if backend == "numba":
        if not numba_cpu.available():
            raise ValueError("GraphLaplacian: backend 'numba' needs numba, which is not importable "
                             "(pip install numba; backend 'torch' runs without it)")
        if device.type != "cpu":
            raise ValueError(f"GraphLaplacian: backend 'numba' runs on the CPU only, the inputs are on {device}")
    return backend


def _fast_sweep(name):
    if name == "numba":
        return numba_cpu.sweep_tiles
    if name == "reference":
        raise ValueError("GraphLaplacian: backend 'reference' has no hand-written backward: "
                         "use graph_laplacian_loss or graph_laplacian_reference")
    return functools.partial(torch_sweeps.sweep_tiles, name)


def _graph_laplacian_forward(
    pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, backend, want_grad
):
    """Checks, then (loss, dloss/dpred) in the work dtype; dloss/dpred is None unless want_grad."""
    check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
    check_inputs(pred, left, curr, fine)
    sweep = _fast_sweep(resolve_backend(backend, pred.device))
    dtype = work_dtype(pred.dtype)
    p = patch_size
    n = pred.shape[0] * (pred.shape[2] // p) * (pred.shape[3] // p)
    if n == 0:
        grad = torch.zeros(pred.shape, dtype=dtype, device=pred.device) if want_grad else None
        return pred.new_zeros((), dtype=dtype), grad
    # The exemplar maps are not kept beside the tiles, which hold the same values (peak memory).
    total, laplacian_s = sweep(
        to_patches(torch.cat([*exemplars(left, curr, fine, w_left, w_curr, w_fine, dtype),
                              pred.detach().to(dtype)], dim=1), p),
        p, alpha_l2_offsets(p, alpha, dtype, pred.device), min_degree, want_grad,
    )
    loss = (total / n).to(dtype)
    if not want_grad:
        return loss, None
    return loss, from_patches(laplacian_s.mul_(2.0 / n), pred.shape, p)


class GraphLaplacianFunction(torch.autograd.Function):
    """loss = mean over patches of s^T L s; backward = 2 L s / n_patches * top_diff.

    L s is accumulated during the forward sweep (building the graphs is the costly part, so it is
    done once) and saved for the backward. left, curr and fine get no gradient. ``backend``: any
    of BACKENDS but "reference".
    """

    @staticmethod
    def forward(ctx, pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, backend):
        want_grad = ctx.needs_input_grad[0]
        loss, grad = _graph_laplacian_forward(
            pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, backend, want_grad
        )
        if want_grad:
            ctx.save_for_backward(grad)
        return loss.to(pred.dtype)

    @staticmethod
    def backward(ctx, top_diff):
        (grad,) = ctx.saved_tensors
        # Caffe scales the bottom diff by the top diff (the loss weight).
        bottom_diff = (grad * top_diff.to(grad.dtype)).to(top_diff.dtype)
        return (bottom_diff,) + (None,) * 10


def graph_laplacian_loss(
    pred, left, curr, fine, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4,
    backend="auto",
):
    """Mean over patches of the graph Laplacian regulariser s^T L s (see the module docstring).

    pred, curr, fine: B x 1 x H x W; left: B x 3 x H x W BGR 0..255 or B x 1 x H x W gray.
    Returns a 0-dim tensor; only pred receives a gradient (2 L s / n_patches). ``backend``: one
    of BACKENDS.
    """
    _check_backend(backend)
    if backend == "reference":
        return graph_laplacian_reference(pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine,
                                         min_degree)
    if torch.is_grad_enabled() and isinstance(pred, torch.Tensor) and pred.requires_grad:
        return GraphLaplacianFunction.apply(
            pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, backend
        )
    # No gradient wanted (inference, torch.no_grad()): skip accumulating L s. The Function
    # cannot tell by itself: its forward always runs with grad mode off.
    loss, _ = _graph_laplacian_forward(
        pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, backend, False
    )
    return loss.to(pred.dtype)


class GraphLaplacianLayer(nn.Module):
    """Caffe-style layer: bottoms (pred, left, curr, fine) -> top loss; parameters as in the paper.

    patch_size 20, alpha 0.2, w_left 0.3, w_curr 1.0, w_fine 0.8, min_degree 4 are the paper's
    values (Pang et al., CVPR 2018: patch size and w_* in Sec. 5.1, alpha in Eq. (2), min_degree
    from Sec. 4.1's "at least 4 edges"). The loss weight 1.5 (Sec. 5.1, the third term of
    Eq. (5)) is applied by the caller.
    ``backend`` is not a Caffe parameter: it picks the implementation (BACKENDS).
    """

    def __init__(self, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4,
                 backend="auto"):
        super().__init__()
        check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
        _check_backend(backend)
        self.patch_size = patch_size
        self.alpha = alpha
        self.w_left = w_left
        self.w_curr = w_curr
        self.w_fine = w_fine
        self.min_degree = min_degree
        self.backend = backend

    def forward(self, pred, left, curr, fine):
        return graph_laplacian_loss(
            pred, left, curr, fine,
            self.patch_size, self.alpha, self.w_left, self.w_curr, self.w_fine, self.min_degree, self.backend,
        )

    def extra_repr(self):
        return (
            f"patch_size={self.patch_size}, alpha={self.alpha}, w_left={self.w_left}, w_curr={self.w_curr}, "
            f"w_fine={self.w_fine}, min_degree={self.min_degree}, backend={self.backend!r}"
        )
