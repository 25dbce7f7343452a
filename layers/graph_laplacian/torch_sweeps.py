"""Backends "offsets", "windows" and "torch" (any device): the exact eps^2 of every patch, the
patches sorted by their limit min(eps^2, d2_max), one sweep over the vertex pairs, and L s back
in patch order. "torch" takes the sweep that the cost model finds cheaper for the call's limits:
the offset sweep for many patches, the windowed sweep for few (docs/graph_laplacian.md).
"""
import torch

from . import offsets, windows
from ._common import denormal_free_d2
from ._torch_common import epsilon2, patch_last


def cost_model_sweep(planes, patch_size, alpha_l2_table, edge_limit, want_grad):
    """Backend "torch": offsets.sweep or windows.sweep, whichever costs less by the cost model."""
    groups, window_cost = windows.plan(edge_limit, alpha_l2_table, patch_size)
    if offsets.cost(edge_limit, alpha_l2_table, patch_size) < window_cost:
        return offsets.sweep(planes, patch_size, alpha_l2_table, edge_limit, want_grad)
    return windows.sweep(planes, patch_size, alpha_l2_table, edge_limit, want_grad, groups)


def _sweep(name):
    # Looked up per call, so that a test can replace offsets.sweep or windows.sweep.
    return {"offsets": offsets.sweep, "windows": windows.sweep, "torch": cost_model_sweep}[name]


def sweep_tiles(name, tiles, patch_size, alpha_l2_table, min_degree, want_grad):
    """The backend interface (see ``layers.graph_laplacian``): (sum_patches s^T L s as a float64
    0-dim tensor, L s as N x m or None). tiles: 4 x N x m (f_left, f_curr, f_fine, s)."""
    p = patch_size
    n = tiles.shape[1]
    feats = tiles[:3]
    eps2 = epsilon2(patch_last(feats, p), feats, p, alpha_l2_table, min_degree)
    del feats
    edge_limit, order = eps2.clamp(max=denormal_free_d2(tiles.dtype)).sort(descending=True)
    # Sorting whole rows of the patch-major tiles is a fast gather; the sweeps want patch-last.
    planes = patch_last(tiles.index_select(1, order), p)
    loss, laplacian_s = _sweep(name)(planes, p, alpha_l2_table, edge_limit, want_grad)
    if not want_grad:
        return loss, None
    unsorted = torch.empty(n, p * p, dtype=planes.dtype, device=planes.device)
    unsorted.index_copy_(0, order, laplacian_s.reshape(p * p, n).t())
    return loss, unsorted
