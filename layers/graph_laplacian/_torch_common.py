"""What the torch backends (offsets, windows, torch) share: the exact eps^2 of every patch and the
strided pair windows it is computed with (docs/graph_laplacian.md, "Exact eps^2")."""
import math

import torch

from ._common import denormal_free_d2, pair_d2_

# Speed knobs only (results do not depend on them), tuned on the benchmark's synthetic scenes
# and on the shipped model's training crops: the Chebyshev radius of the neighbourhood that
# certifies a vertex's k-th distance is within the bound of eps^2 (2: 5 x 5; about 1.5 % of the
# vertices then need a dense row), and the number of seed vertices per patch whose exact k-th
# distance gives that bound.
NEAR_RADIUS = 2
SEED_VERTICES = 2
# Patches per chunk of the eps^2 search and of the offset sweep: keeps their temporaries at a
# few MiB (peak memory low).
CHUNK_PATCHES = 512
# Dense rows (vertices) per chunk when computing exact k-th nearest distances.
CHUNK_ROWS = 1024


def patch_last(tiles, patch_size):
    """C x N x m -> C x P x P x N: the patch index innermost, so the pairs of one offset (dy, dx)
    are long contiguous runs and every elementwise operation vectorises over patches."""
    c, n, _ = tiles.shape
    return tiles.transpose(1, 2).contiguous().view(c, patch_size, patch_size, n)


def alpha_l2_dense(alpha_l2_table, patch_size):
    """m x m table of alpha * l_ij^2 (m = P^2, row-major vertex order) with +inf on the diagonal.

    The inf removes self-loops both from the k-th nearest selection and from the edges.
    """
    p = patch_size
    # table[(yi, xi), (yj, xj)] = offsets[yj - yi + p - 1, xj - xi + p - 1]: for each vertex i a
    # P x P window of the offsets table, read as a strided view (flipped back along i) and copied.
    offsets = alpha_l2_table.contiguous()
    s0, s1 = offsets.stride()
    windows = offsets.as_strided((p, p, p, p), (s0, s1, s0, s1))  # [p-1-yi, p-1-xi, yj, xj]
    table = windows.flip(0, 1).reshape(p * p, p * p)
    table.fill_diagonal_(float("inf"))
    return table


def window_rows(extent):
    """(dy, dx0, width) of one patch group: at row offset dy the pairs dx = dx0 .. dx0 + width - 1
    (dx >= 1 for dy = 0, so that each unordered pair is visited once)."""
    rows = []
    for dy, reach in enumerate(extent):
        dx0 = 1 if dy == 0 else -reach
        if reach - dx0 + 1 > 0:
            rows.append((dy, dx0, reach - dx0 + 1))
    return rows


def step_slots(rows, patch_size):
    """Pair slots per patch of the largest step of ``rows``: sizes the step buffer."""
    return max(((patch_size - dy) * width * patch_size for dy, _, width in rows), default=0)


def rows_alpha_l2(rows, alpha_l2_table, patch_size):
    """alpha * l^2 of each step's dx run, shaped width x 1 x 1 to broadcast over its slots."""
    p = patch_size
    return [alpha_l2_table[dy + p - 1, dx0 + p - 1 : dx0 + p - 1 + width].reshape(width, 1, 1)
            for dy, dx0, width in rows]


class PairWindows:
    """Vertex pairs of a chunk of patches, a row offset dy at a time, as strided windows.

    planes: C x P x P x n (patch last). The columns are padded by ``pad`` on each side with
    plane 0 = +inf and the other planes 0, so a pair whose partner falls outside the patch has
    d^2 = inf: never an edge, never within a bound. A step (dy, dx0, width) covers the pairs
    (a, b = a + (dy, dx)) for dx = dx0 .. dx0 + width - 1 and every a in the first P - dy rows,
    as C x (P - dy) x width x P x n slots.
    """

    def __init__(self, planes, pad, widest, slots):
        c, p, _, n = planes.shape
        self.p, self.pad, self.n = p, pad, n
        padded = planes.new_empty(c, p, p + 2 * pad, n)
        padded[0, :, :pad] = float("inf")
        padded[0, :, p + pad :] = float("inf")
        padded[1:, :, :pad] = 0
        padded[1:, :, p + pad :] = 0
        padded[:, :, pad : pad + p] = planes
        self.padded = padded
        self.buffer = planes.new_empty(c * slots * n)
        self.widest = widest
        self.partner = self.sums = None  # allocated by the first accumulate

    def diff(self, dy, dx0, width):
        """f(a) - f(b) for the step's pairs: C x h x width x P x n, in the reused buffer."""
        padded = self.padded
        s = padded.stride()
        shape = (padded.shape[0], self.p - dy, width, self.p, self.n)
        a = padded.as_strided(shape, (s[0], s[1], 0, s[2], s[3]), padded.storage_offset() + self.pad * s[2])
        b = padded.as_strided(shape, (s[0], s[1], s[2], s[2], s[3]),
                              padded.storage_offset() + dy * s[1] + (self.pad + dx0) * s[2])
        out = self.buffer[: math.prod(shape)].view(shape)
        return torch.sub(a, b, out=out)

    def accumulate(self, target, values, dy, dx0, width, partner_sign):
        """target[a] += sum of the step's values at a; target[b] += partner_sign * the same at b.

        target: P x P x n; values: h x width x P x n. The partners' sums are read through a
        diagonal view of the zero-padded copy: a gather, not a scatter.
        """
        p, pad, n = self.p, self.pad, self.n
        if self.partner is None:
            # Per-pair values by (row, dx, column), columns padded with zeros that stay zero.
            self.partner = values.new_zeros(p, self.widest, p + 2 * pad, n)
            self.sums = values.new_empty(p * p * n)
        h = p - dy
        sums = self.sums[: h * p * n].view(h, p, n)
        target[:h].add_(torch.sum(values, dim=1, out=sums))
        self.partner[:h, :width, pad : pad + p].copy_(values)
        z = self.partner.stride()
        # b = (r + dy, col): its pairs are a = (r, col - dx0 - j) for j = 0 .. width - 1.
        gathered = self.partner.as_strided((h, p, width, n), (z[0], z[2], z[1] - z[2], z[3]),
                                           self.partner.storage_offset() + (pad - dx0) * z[2])
        target[dy:].add_(torch.sum(gathered, dim=2, out=sums), alpha=partner_sign)


def _kth_nearest_rows(feats, patch_idx, vertex_idx, alpha_l2_rows, min_degree, bound=None):
    """Exact d^2 from each listed vertex to its min_degree-th nearest other vertex (dense rows).

    feats: 3 x N x m exemplars (patch-major); patch_idx, vertex_idx: V indices. With ``bound``
    (N values), rows that already have min_degree neighbours within their patch's bound return
    -inf instead (their k-th distance cannot exceed the bound), which skips their selection.
    Returns V values.
    """
    total = patch_idx.numel()
    kth = feats.new_full((total,), -float("inf"))
    m = feats.shape[2]
    chunk = max(1, min(CHUNK_ROWS, total))
    # Buffers reused across chunks: fresh pages for every chunk cost as much as the arithmetic.
    rows_buf, al2_buf, within_buf = (feats.new_empty(c * chunk * m) for c in (3, 1, 1))
    for start in range(0, total, chunk):
        p = patch_idx[start : start + chunk]
        v = vertex_idx[start : start + chunk]
        k = p.numel()
        rows = torch.index_select(feats, 1, p, out=rows_buf[: 3 * k * m].view(3, k, m))  # 3 x V x m
        own = rows.gather(2, v.view(1, -1, 1).expand(3, -1, 1))  # 3 x V x 1
        al2 = torch.index_select(alpha_l2_rows, 0, v, out=al2_buf[: k * m].view(k, m))
        d2 = pair_d2_(rows.sub_(own), al2)  # V x m, inf at the vertex itself
        if bound is None:
            todo = slice(None)
        else:
            within = torch.le(d2, bound.index_select(0, p)[:, None], out=within_buf[: k * m].view(k, m)).sum(dim=1)
            todo = torch.nonzero(within < min_degree).squeeze(1)
        # Partial selection: topk of k values costs far less than a full sort or kthvalue.
        kth[start : start + k][todo] = d2[todo].topk(min_degree, dim=1, largest=False, sorted=False).values.amax(dim=1)
    return kth


def epsilon2(feats, feats_rows, patch_size, alpha_l2_table, min_degree):
    """Exact eps^2 per patch: max over vertices of the min_degree-th nearest d^2.

    feats: 3 x P x P x N exemplars; feats_rows: the same as 3 x N x m. Returns N values.
    """
    p = patch_size
    n = feats.shape[-1]
    m = p * p
    d2_max = denormal_free_d2(feats.dtype)
    dense = alpha_l2_dense(alpha_l2_table, p)
    reach = min(NEAR_RADIUS, p - 1)
    near = window_rows([reach] * (reach + 1))  # the (2 reach + 1)^2 neighbourhood, each pair once
    near_alpha_l2 = rows_alpha_l2(near, alpha_l2_table, p)
    slots = step_slots(near, p)
    eps2 = []
    for start in range(0, n, CHUNK_PATCHES):
        f = feats[..., start : start + CHUNK_PATCHES]
        nc = f.shape[-1]
        windows = PairWindows(f, reach, 2 * reach + 1, slots)
        # d^2 to the spatial neighbours, and a soft degree sum_j exp(-d_ij^2) over them: vertices
        # with a low soft degree are the likely owners of the largest k-th nearest distance.
        # (Partners outside the patch have d^2 = inf and add exp(-d2_max): a ranking only.)
        planes = []
        soft_degree = f.new_zeros(p, p, nc)
        for (dy, dx0, width), al2 in zip(near, near_alpha_l2):
            d2 = pair_d2_(windows.diff(dy, dx0, width), al2)
            planes.append(d2.clone())
            windows.accumulate(soft_degree, d2.clamp_(max=d2_max).neg_().exp_(), dy, dx0, width, 1)
        # Lower bound of eps^2: the exact k-th distance of the seed vertices.
        seeds = soft_degree.reshape(m, nc).t().topk(min(SEED_VERTICES, m), dim=1, largest=False).indices  # nc x J
        patch_idx = torch.arange(start, start + nc, device=f.device).repeat_interleave(seeds.shape[1])
        bound = _kth_nearest_rows(feats_rows, patch_idx, seeds.reshape(-1), dense, min_degree)
        bound = bound.reshape(nc, -1).amax(dim=1)
        # A vertex with >= k neighbours within the bound has its k-th distance <= bound: it cannot
        # raise the maximum. Only the others need their dense row. (Float masks: comparisons into
        # bool tensors are several times slower on CPU.)
        count = f.new_zeros(p, p, nc)
        for (dy, dx0, width), d2 in zip(near, planes):
            windows.accumulate(count, torch.le(d2, bound, out=d2), dy, dx0, width, 1)
        del planes, windows
        # Patches whose bound already reaches d2_max need no exact eps^2: the sweeps treat every
        # pair beyond d2_max alike whatever eps is.
        count[..., bound >= d2_max] = min_degree
        open_y, open_x, open_patch = torch.nonzero(count < min_degree, as_tuple=True)
        bound_all = f.new_zeros(n)
        bound_all[start : start + nc] = bound
        kth = _kth_nearest_rows(
            feats_rows, open_patch + start, open_y * p + open_x, dense, min_degree, bound=bound_all
        )
        eps2.append(bound.scatter_reduce(0, open_patch, kth, reduce="amax"))
    return torch.cat(eps2)
