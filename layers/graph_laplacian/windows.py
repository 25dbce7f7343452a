"""Backend "windows": the torch sweep in row-offset windows, and the cost model of backend "torch".

One step takes one row offset dy and every dx of it at once, for a chunk of patches, as
4 x (P - dy) x width x P x n pair slots read through a strided view of the planes with padded
columns (f_left = +inf there: d^2 = inf, never an edge); the partners' share of L s is a sum over
a diagonal view of a zero-padded copy, not a scatter. About 10x fewer steps than the offset
sweep for more slots: the way for few patches (a training crop), where the per-operation cost
dominates. Measurements: docs/graph_laplacian.md.

Patches are sorted by their limit min(eps^2, d2_max); ``plan`` groups them into contiguous runs
swept with one window each (the first, widest patch's reach), minimising the cost model, which
also gives the figure that backend "torch" compares with ``offsets.cost``. Grouping and chunking
are speed choices: the pairs a window covers beyond a patch's own reach are masked like any
non-edge.
"""
import torch

from ._common import denormal_free_d2, pair_d2_
from ._torch_common import PairWindows, rows_alpha_l2, step_slots, window_rows

# Pair slots per plane in one window step (1 MiB in float32). The cost model, in units of the
# time of one pair slot of the offset sweep (measured on CPU): the fixed cost of a window step
# (Python and dispatch) and a window slot's cost (fewer passes per slot, but more slots).
WINDOW_SLOTS = 1 << 18
WINDOW_STEP_COST = 8000
WINDOW_SLOT_COST = 0.75


def window_extents(edge_limit, alpha_l2_table, patch_size):
    """extent[i, dy] = the largest dx >= 0 with alpha * l^2(dy, dx) <= edge_limit[i] (N x P, int).

    alpha * l^2 <= d^2, so a pair (dy, dx) with |dx| > extent[i, dy] has no edge in patch i.
    Read from the same table as every d^2, so the bound and the pairs' values agree bit for bit.
    """
    p = patch_size
    half = alpha_l2_table[p - 1 :, p - 1 :].contiguous()  # dy, dx >= 0; increasing along dx
    limits = edge_limit.reshape(1, -1).expand(p, -1).contiguous()
    return (torch.searchsorted(half, limits, right=True) - 1).t()


def _patches_per_chunk(rows, patch_size):
    """Patches per chunk of a window group, so that a step fills about WINDOW_SLOTS slots."""
    return max(1, WINDOW_SLOTS // max(1, step_slots(rows, patch_size)))


def window_groups(extents, patch_size):
    """Contiguous ranges (start, stop, extent) of the limit-sorted patches swept with one window.

    A group uses its first (widest) patch's window; a window step costs WINDOW_STEP_COST,
    and each of its slots WINDOW_SLOT_COST. The split that minimises the total is found exactly
    over the runs of equal widest reach (at most patch_size of them). Returns (groups, cost).
    """
    p = patch_size
    n = extents.shape[0]
    reach = extents[:, 0].tolist()  # the widest reach of a patch is at dy = 0
    heads = [i for i in range(n) if i == 0 or reach[i] != reach[i - 1]]
    bounds = heads + [n]
    head_extents = [extents[i].tolist() for i in heads]
    slots, steps, chunks = [], [], []
    for extent in head_extents:
        rows = window_rows(extent)
        slots.append(sum((p - dy) * width * p for dy, _, width in rows))
        steps.append(len(rows))
        chunks.append(_patches_per_chunk(rows, p))
    runs = len(heads)
    best, split = [0.0] * (runs + 1), [runs] * (runs + 1)
    for i in range(runs - 1, -1, -1):
        if steps[i] == 0:  # this run and every later one (smaller limits) has no edge at all
            continue
        best[i], split[i] = min(
            (steps[i] * WINDOW_STEP_COST * -(-(bounds[j] - bounds[i]) // chunks[i])
             + (bounds[j] - bounds[i]) * slots[i] * WINDOW_SLOT_COST + best[j], j)
            for j in range(i + 1, runs + 1)
        )
    groups, i = [], 0
    while i < runs and steps[i]:
        groups.append((bounds[i], bounds[split[i]], head_extents[i]))
        i = split[i]
    return groups, best[0]


def plan(edge_limit, alpha_l2_table, patch_size):
    """(groups, cost) of the windowed sweep for these limits (see ``window_groups``)."""
    return window_groups(window_extents(edge_limit, alpha_l2_table, patch_size), patch_size)


def sweep(planes, patch_size, alpha_l2_table, edge_limit, want_grad, groups=None):
    """sum_patches s^T L s (float64) and, with want_grad, L s (P x P x N), in row-offset windows.

    The same contract as ``offsets.sweep``; ``groups``: from ``plan`` (computed when None).
    """
    p = patch_size
    n = planes.shape[-1]
    if groups is None:
        groups, _ = plan(edge_limit, alpha_l2_table, p)
    d2_max = denormal_free_d2(planes.dtype)
    total = []
    laplacian_s = planes.new_zeros(p, p, n) if want_grad else None
    for start, stop, extent in groups:
        rows = window_rows(extent)
        pad = extent[0]  # the widest reach: every |dx| of the group
        widest = max(width for _, _, width in rows)
        chunk = _patches_per_chunk(rows, p)
        alpha_l2 = rows_alpha_l2(rows, alpha_l2_table, p)
        for c0 in range(start, stop, chunk):
            c1 = min(stop, c0 + chunk)
            windows = PairWindows(planes[..., c0:c1], pad, widest, step_slots(rows, p))
            limit = edge_limit[c0:c1]
            for (dy, dx0, width), al2 in zip(rows, alpha_l2):
                diff = windows.diff(dy, dx0, width)
                d2 = pair_d2_(diff[:3], al2)  # in diff[0]
                mask = torch.le(d2, limit, out=diff[1])
                # exp(-d^2) beyond d2_max is a denormal (slow): clamp first; those pairs are
                # masked anyway (limit <= d2_max).
                ds = diff[3]
                w_ds = d2.clamp_(max=d2_max).neg_().exp_().mul_(mask).mul_(ds)
                total.append(torch.dot(w_ds.view(-1), ds.view(-1)))
                if want_grad:
                    windows.accumulate(laplacian_s[..., c0:c1], w_ds, dy, dx0, width, -1)
    loss = torch.stack(total).double().sum() if total else planes.new_zeros((), dtype=torch.float64)
    return loss, laplacian_s
