"""Backend "offsets": the torch sweep one vertex-pair offset (dy, dx) at a time.

Each step is a long elementwise operation over the exact pairs of one offset in a chunk of
patches (patches innermost): the way for many patches, where the per-step cost is amortised
(the paper's 6 x 640 x 640 batch). ``cost`` is this sweep's figure in the cost model
of backend "torch" (see windows.py).
"""
import torch

from ._common import denormal_free_d2, half_offsets_alpha_l2, pair_d2_
from . import _torch_common

# The fixed cost of one offset step (Python and dispatch), in units of the time of one of its
# pair slots (measured on CPU).
OFFSET_STEP_COST = 4600


def _pair_slices(patch_size, dy, dx):
    """Index slices (rows, cols) of the vertices a and b = a + (dy, dx) that lie in the patch."""
    p = patch_size
    rows_a, rows_b = slice(0, p - dy), slice(dy, p)
    if dx >= 0:
        cols_a, cols_b = slice(0, p - dx), slice(dx, p)
    else:
        cols_a, cols_b = slice(-dx, p), slice(0, p + dx)
    return (rows_a, cols_a), (rows_b, cols_b)


def _prefix_at_least(descending, value):
    """Number of leading entries of a descending list that are >= value (binary search)."""
    lo, hi = 0, len(descending)
    while lo < hi:
        mid = (lo + hi) // 2
        if descending[mid] >= value:
            lo = mid + 1
        else:
            hi = mid
    return lo


def cost(edge_limit, alpha_l2_table, patch_size):
    """The cost model's figure for ``sweep``: its steps and exact pair slots."""
    p = patch_size
    offsets, al2 = half_offsets_alpha_l2(alpha_l2_table, p)
    al2 = al2.to(device="cpu", dtype=edge_limit.dtype)
    pairs = torch.tensor([0] + [(p - dy) * (p - abs(dx)) for dy, dx in offsets]).cumsum(0)
    live = torch.searchsorted(al2, edge_limit.cpu(), right=True)  # al2 ascending (sorted by l^2)
    chunk = _torch_common.CHUNK_PATCHES
    steps = sum(live[start].item() for start in range(0, live.numel(), chunk))
    return steps * OFFSET_STEP_COST + pairs[live].sum().item()


def sweep(planes, patch_size, alpha_l2_table, edge_limit, want_grad):
    """sum_patches s^T L s (float64) and, with want_grad, L s (P x P x N), one offset at a time.

    planes: 4 x P x P x N = (f_left, f_curr, f_fine, s); edge_limit: N values min(eps^2, d2_max)
    in descending order. For each pair (a, b = a + (dy, dx)) with d^2 <= limit: w = exp(-d^2),
    loss += w (s_a - s_b)^2, (L s)_a += w (s_a - s_b), (L s)_b -= w (s_a - s_b).
    """
    p = patch_size
    n = planes.shape[-1]
    d2_max = denormal_free_d2(planes.dtype)
    half, al2 = half_offsets_alpha_l2(alpha_l2_table, p)
    offsets = [(dy, dx, value) for (dy, dx), value in zip(half, al2.tolist())]
    limits = edge_limit.tolist()
    total = []
    laplacian_s = planes.new_empty(p, p, n) if want_grad else None
    chunk = min(n, _torch_common.CHUNK_PATCHES)
    # One reused buffer for the pair differences; every later step works in place in it. The
    # sweep is bound by memory traffic: fewer and cache-resident temporaries are what make it fast.
    diff_buf = planes.new_empty(4 * p * (p - 1) * chunk)  # p (p - 1): most pairs of one offset
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        chunk_limits = limits[start:stop]
        x = planes[..., start:stop].contiguous()
        limit = edge_limit[start:stop]
        g = planes.new_zeros(p, p, stop - start) if want_grad else None
        for dy, dx, al2 in offsets:
            # alpha * l^2 <= d^2: patches whose limit is below alpha * l^2 have no such edge.
            # Limits are sorted (descending), so the patches with an edge form a prefix.
            live = _prefix_at_least(chunk_limits, al2)
            if live == 0:
                break  # offsets are sorted by l^2: no later offset has an edge in this chunk
            (ra, ca), (rb, cb) = _pair_slices(p, dy, dx)
            h, w = ra.stop - ra.start, ca.stop - ca.start
            diff_out = diff_buf[: 4 * h * w * live].view(4, h, w, live)
            diff = torch.sub(x[:, ra, ca, :live], x[:, rb, cb, :live], out=diff_out)
            d2 = pair_d2_(diff[:3], al2)  # in diff[0]
            # An edge iff d^2 <= limit = min(eps^2, d2_max) (ties are edges). The float mask goes
            # to diff[1], free now. exp(-d^2) beyond d2_max is a denormal (slow): clamp first;
            # those pairs are masked anyway.
            mask = torch.le(d2, limit[:live], out=diff[1])
            weight = d2.clamp_(max=d2_max).neg_().exp_().mul_(mask)
            ds = diff[3]
            if want_grad:
                w_ds = weight.mul_(ds)
                total.append(torch.dot(w_ds.view(-1), ds.view(-1)))
                g[ra, ca, :live].add_(w_ds)
                g[rb, cb, :live].sub_(w_ds)
            else:
                total.append(torch.dot(weight.view(-1), torch.mul(ds, ds, out=diff[2]).view(-1)))
        if want_grad:
            laplacian_s[..., start:stop] = g
    loss = torch.stack(total).double().sum() if total else planes.new_zeros((), dtype=torch.float64)
    return loss, laplacian_s
