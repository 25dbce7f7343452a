"""Backend "numba": compiled CPU loops of GraphLaplacianLayer, the same graphs, loss and L s as the
torch sweeps (torch_sweeps.py) in a few passes over each vertex pair instead of about twenty.

Per patch, in the work dtype and without fast-math in any loop that computes a d^2, so that every
d^2 has the bits of the torch path: ((q_left + q_curr) + q_fine) + alpha l^2, q_k = (f_k(i) -
f_k(j))^2, and the pair that defines eps^2 and every tie at it compare alike:

1. ``_limits``: min(eps^2, d2_max), exactly. Every vertex's min_degree nearest among its
   spatial neighbours (l^2 <= 4 for min_degree 4) in vectorised passes; the vertices whose k-th
   d^2 there is below the next alpha l^2 (a lower bound of any later d^2) are done and start the
   maximum. Each other vertex goes on through the offsets in order of growing alpha l^2 until no
   later one can enter its nearest, or it has min_degree within the maximum so far.
2. ``_pair_d2``: for each offset (dy, dx) with alpha l^2 <= limit, one flat loop over the
   vertices a of the patch (a column mask drops the pairs that wrap around a row), writing
   -d^2 where d^2 <= limit and -inf elsewhere; branch-free, so the compiler vectorises it.
3. w = exp(-d^2) by numpy's vectorised exp (exp(-inf) = 0 masks the non-edges; no d^2 above
   d2_max reaches it, so no denormal does either).
4. ``_accumulate``: loss += w (s_a - s_b)^2 (float64 per patch), (L s)_a += w (s_a - s_b),
   (L s)_b -= w (s_a - s_b), over the same slots in the same order.

Steps 2 - 4 run on chunks of patches whose pair slots fit a cache-sized buffer, so memory stays
bounded for any batch; the patches are split over ``torch.get_num_threads()`` Python threads
(the loops release the GIL). Without numba, ``available()`` is False and backend "auto" takes
the torch sweeps, as on every device other than the CPU.
"""
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor
import functools

import numpy as np
import torch

from ._common import denormal_free_d2, half_offsets

try:
    import numba
except ImportError:  # backend "auto" takes the torch sweeps instead
    numba = None

# Candidate pair slots per chunk: the d^2 / w buffer (1 MiB in float32) stays in cache.
_CHUNK_SLOTS = 1 << 18

# The loops' offset tables (see _tables).
Tables = namedtuple("Tables", "dy dx al2 offset half_al2 span column column_of near slots")


def available():
    """Whether the compiled loops can run (numba is installed)."""
    return numba is not None


def _njit(function=None, **options):
    """numba.njit(cache=True, nogil=True, **options); the plain function without numba (then
    available() is False and nothing calls it)."""
    if function is None:
        return lambda f: _njit(f, **options)
    return numba.njit(cache=True, nogil=True, **options)(function) if numba is not None else function


@_njit
def _patch_limit(fl, fc, ff, p, tables, d2_max, best, row, nearest):
    """min(eps^2, d2_max) of one patch: the largest d^2 from a vertex to its min_degree-th
    nearest other vertex (buffers: best min_degree x P^2, row P^2, nearest min_degree).

    First, for the ``near`` nearest pair offsets, every vertex's min_degree smallest d^2, in flat
    loops over the vertices (vectorised). A vertex is done when the next offset's alpha l^2 (a
    lower bound of any later d^2) exceeds its k-th value: the largest such value starts the
    maximum. Every other vertex goes on through the offsets in order of growing alpha l^2 and
    stops when no later one can enter its nearest, or as soon as it has min_degree within the
    maximum so far (then it cannot raise it).
    """
    dy, dx, al2, span = tables.dy, tables.dx, tables.al2, tables.span
    m = p * p
    k = best.shape[0]
    best[:, :] = np.inf
    for o in range(tables.near):
        off, keep, a = tables.offset[o], tables.column[tables.column_of[o]], tables.half_al2[o]
        for i in range(span[o]):
            j = i + off
            ql, qc, qf = fl[i] - fl[j], fc[i] - fc[j], ff[i] - ff[j]
            d2 = ((ql * ql + qc * qc) + qf * qf) + a
            row[i] = d2 if keep[i] != 0 else np.inf
        # Both vertices of each pair take d^2 into their ascending min_degree smallest, one after
        # the other: a compare-exchange step per rank, descending (rank t - 1 is still the old one).
        for side in range(2):
            shift = off if side else np.uint64(0)
            for t in range(k - 1, 0, -1):
                lower, upper = best[t - 1, shift:], best[t, shift:]
                for i in range(span[o]):
                    upper[i] = max(lower[i], min(upper[i], row[i]))
            lowest = best[0, shift:]
            for i in range(span[o]):
                lowest[i] = min(lowest[i], row[i])
    # the full offsets (both directions) of the first ``near`` pair offsets come first in dy, dx
    after = 2 * tables.near
    bound = al2[after] if after < al2.shape[0] else np.inf
    row[0] = -np.inf
    patch_max = row[0]  # in the work dtype, as every d^2 it is compared with
    for i in range(m):
        if best[k - 1, i] < bound and best[k - 1, i] > patch_max:
            patch_max = best[k - 1, i]
    if patch_max >= d2_max:
        return d2_max
    for i in range(m):
        kth = best[k - 1, i]
        if kth < bound or kth <= patch_max:
            continue
        for t in range(k):  # contiguous for the insertions below
            nearest[t] = best[t, i]
        yi, xi = i // p, i % p
        vl, vc, vf = fl[i], fc[i], ff[i]
        for o in range(after, al2.shape[0]):
            a = al2[o]
            if a > kth or kth <= patch_max:
                break
            yj, xj = yi + dy[o], xi + dx[o]
            if yj < 0 or yj >= p or xj < 0 or xj >= p:
                continue
            j = yj * p + xj
            ql, qc, qf = vl - fl[j], vc - fc[j], vf - ff[j]
            d2 = ((ql * ql + qc * qc) + qf * qf) + a
            if d2 < kth:  # insert into the ascending min_degree smallest
                t = k - 1
                while t > 0 and nearest[t - 1] > d2:
                    nearest[t] = nearest[t - 1]
                    t -= 1
                nearest[t] = d2
                kth = nearest[k - 1]
        if kth > patch_max:
            patch_max = kth
            if patch_max >= d2_max:
                return d2_max
    return patch_max


@_njit
def _limits(f, p, first, last, tables, min_degree, d2_max, out):
    """out[n] = min(eps^2, d2_max) of patches first .. last - 1 (f: 3 x N x P^2)."""
    best = np.empty((min_degree, p * p), f.dtype)
    row = np.empty(p * p, f.dtype)
    nearest = np.empty(min_degree, f.dtype)
    for n in range(first, last):
        out[n] = _patch_limit(f[0, n], f[1, n], f[2, n], p, tables, d2_max, best, row, nearest)


@_njit
def _pair_d2(f, limit, first, last, tables, d2):
    """-d^2 of the candidate pairs of patches first .. last - 1, -inf where a pair is no edge
    (exp(-inf) = 0 then masks it); returns the number of slots written.

    offset[o] = dy p + dx > 0 (sorted by alpha l^2): the pairs (a, a + offset[o]) for a in
    0 .. span[o] - 1, column[column_of[o], a] = 0 where a + (dy, dx) wraps around a row (one
    row per dx: the table stays in cache). Flat, branch-free loops the compiler vectorises;
    indices are unsigned, so numba skips its negative-index wrap-around.
    """
    offset, al2, span = tables.offset, tables.half_al2, tables.span
    column, column_of = tables.column, tables.column_of
    pos = np.uint64(0)
    for n in range(first, last):
        fl, fc, ff = f[0, n], f[1, n], f[2, n]
        lim = limit[n]
        for o in range(al2.shape[0]):
            a = al2[o]
            if a > lim:
                break
            off = offset[o]
            keep = column[column_of[o]]
            out = d2[pos : pos + span[o]]
            for i in range(span[o]):
                ql, qc, qf = fl[i] - fl[i + off], fc[i] - fc[i + off], ff[i] - ff[i + off]
                value = ((ql * ql + qc * qc) + qf * qf) + a
                out[i] = -value if (value <= lim) & (keep[i] != 0) else -np.inf
            pos += span[o]
    return pos


@_njit(fastmath={"reassoc"})  # sums may be reordered (vectorised); no d^2 is computed here
def _accumulate(s, w, limit, first, last, tables, loss, laplacian_s, want_grad):
    """loss[n] = sum w (s_a - s_b)^2 and, with want_grad, (L s)_a += w (s_a - s_b), (L s)_b -=
    w (s_a - s_b), over the slots of _pair_d2 (same order), w = exp(-d^2). The partners' share
    goes in a loop of its own: a + offset may be another slot's a, which would stop the
    vectorising of a fused loop."""
    offset, al2, span = tables.offset, tables.half_al2, tables.span
    pos = np.uint64(0)
    w_ds = np.empty(s.shape[1], s.dtype)
    for n in range(first, last):
        sn, g = s[n], laplacian_s[n]
        lim = limit[n]
        total = 0.0
        for o in range(al2.shape[0]):
            if al2[o] > lim:
                break
            off = offset[o]
            run = w[pos : pos + span[o]]
            for i in range(span[o]):
                ds = sn[i] - sn[i + off]
                w_ds[i] = run[i] * ds
                total += w_ds[i] * ds
            if want_grad:
                for i in range(span[o]):
                    g[i] += w_ds[i]
                for i in range(span[o]):
                    g[i + off] -= w_ds[i]
            pos += span[o]
        loss[n] = total


@functools.lru_cache(maxsize=None)
def _tables(patch_size, pair_offsets, alpha_l2, min_degree):
    """The loops' offset tables (``Tables``), with alpha l^2 read from the layer's table (given as
    a tuple of rows, so that it can be a cache key; the values round-trip exactly):

    offset, half_al2, span, column, column_of: the layer's ``pair_offsets`` (one (dy, dx) per
    vertex pair, sorted by l^2) as flat offsets, see _pair_d2; dy, dx, al2: the same offsets in
    both directions, in the same order, for the k-th nearest search; near: how many pair offsets
    the vectorised first pass of _patch_limit takes, all offsets up to an l^2 with at least
    3 min_degree neighbours (l^2 <= 4, 12, for min_degree 4); slots: the candidate slots of the
    first o pair offsets.
    """
    p = patch_size
    table = np.array(alpha_l2)
    every = sorted([o for a, b in pair_offsets for o in ((a, b), (-a, -b))],
                   key=lambda o: (o[0] ** 2 + o[1] ** 2, o))
    dy = np.array([o[0] for o in every], np.int64)
    dx = np.array([o[1] for o in every], np.int64)
    hy = np.array([o[0] for o in pair_offsets], np.int64)
    hx = np.array([o[1] for o in pair_offsets], np.int64)
    offset = (hy * p + hx).astype(np.uint64)
    span = np.minimum((p - hy) * p, p * p - offset.astype(np.int64)).astype(np.uint64)
    x = np.arange(p * p) % p
    shift = np.arange(-(p - 1), p)
    column = ((x[None, :] + shift[:, None] >= 0) & (x[None, :] + shift[:, None] < p)).astype(np.uint8)
    l2 = hy ** 2 + hx ** 2
    cut = l2[min(len(pair_offsets), -(-3 * min_degree // 2)) - 1]  # 2 near >= 3 min_degree offsets
    return Tables(dy=dy, dx=dx, al2=table[dy + p - 1, dx + p - 1], offset=offset,
                  half_al2=table[hy + p - 1, hx + p - 1], span=span, column=column, column_of=hx + p - 1,
                  near=int(np.searchsorted(l2, cut, side="right")),
                  slots=np.concatenate([[0], np.cumsum(span.astype(np.int64))]))


def typed_tables(patch_size, pair_offsets, alpha_l2_offsets, min_degree, dtype):
    """_tables with alpha l^2 in the work dtype (``alpha_l2_offsets``: the layer's table)."""
    tables = _tables(patch_size, pair_offsets, tuple(map(tuple, alpha_l2_offsets.cpu().tolist())), min_degree)
    return tables._replace(al2=tables.al2.astype(dtype), half_al2=tables.half_al2.astype(dtype))


def limits(f, patch_size, tables, min_degree, d2_max):
    """min(eps^2, d2_max) of every patch (f: 3 x N x P^2 exemplars, numpy)."""
    out = np.empty(f.shape[1], f.dtype)
    _limits(f, patch_size, 0, f.shape[1], tables, min_degree, f.dtype.type(d2_max), out)
    return out


def _pairs(f, s, limit, before, first, last, tables, loss, laplacian_s, want_grad):
    """Steps 2 - 4 for patches first .. last - 1; before[i]: the candidate slots of the patches
    ahead of patch i (a cumulative sum from patch 0)."""
    need = before[first + 1 : last + 1] - before[first:last]
    d2 = np.empty(max(_CHUNK_SLOTS, int(need.max(initial=0))), f.dtype)
    start = first
    while start < last:
        # the longest run of patches from ``start`` whose candidate slots fit the buffer
        fit = int(np.searchsorted(before, before[start] + d2.shape[0], side="right")) - 1
        stop = min(last, max(start + 1, fit))
        used = _pair_d2(f, limit, start, stop, tables, d2)
        w = np.exp(d2[:used], out=d2[:used])
        _accumulate(s, w, limit, start, stop, tables, loss, laplacian_s, want_grad)
        start = stop


def _in_threads(function, jobs):
    if len(jobs) == 1:
        function(*jobs[0])
        return
    with ThreadPoolExecutor(len(jobs)) as pool:
        for _ in pool.map(lambda job: function(*job), jobs):
            pass


def _split(weights, parts):
    """Bounds of ``parts`` contiguous ranges of about equal total weight (cumulative ``weights``,
    from 0), each non-empty."""
    n = weights.shape[0] - 1
    cuts = np.searchsorted(weights, weights[-1] * np.arange(1, parts) / parts)
    bounds = np.unique(np.clip(np.concatenate([[0], cuts, [n]]), 0, n))
    return list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))


def sweep(tiles, patch_size, pair_offsets, alpha_l2_offsets, min_degree, d2_max, want_grad, threads):
    """Per-patch loss s^T L s (N float64) and L s (N x m, None unless want_grad).

    tiles: 4 x N x m CPU tensor (f_left, f_curr, f_fine, s) in the work dtype; pair_offsets: the
    layer's one (dy, dx) per vertex pair, sorted by l^2 (_common.half_offsets). The limits are
    split over the threads by patches, the pairs by their candidate slots (balanced work).
    """
    arrays = tiles.detach().contiguous().numpy()
    f, s = arrays[:3], arrays[3]
    n = s.shape[0]
    p = patch_size
    tables = typed_tables(p, pair_offsets, alpha_l2_offsets, min_degree, f.dtype)
    d2_max = f.dtype.type(d2_max)
    parts = max(1, min(threads, n))
    limit = np.empty(n, f.dtype)
    _in_threads(_limits, [(f, p, a, b, tables, min_degree, d2_max, limit)
                          for a, b in _split(np.arange(n + 1), parts)])
    live = np.searchsorted(tables.half_al2, limit, side="right")  # pair offsets with alpha l^2 <= limit
    before = np.concatenate([[0], np.cumsum(tables.slots[live])])
    loss = np.zeros(n, np.float64)
    laplacian_s = np.zeros((n, s.shape[1]) if want_grad else (n, 0), f.dtype)
    _in_threads(_pairs, [(f, s, limit, before, a, b, tables, loss, laplacian_s, want_grad)
                         for a, b in _split(before, parts)])
    return loss, (laplacian_s if want_grad else None)


def sweep_tiles(tiles, patch_size, alpha_l2_table, min_degree, want_grad):
    """The backend interface (see ``layers.graph_laplacian``): (sum_patches s^T L s as a float64
    0-dim tensor, L s as N x m or None), over ``torch.get_num_threads()`` threads."""
    per_patch, laplacian_s = sweep(tiles, patch_size, half_offsets(patch_size), alpha_l2_table, min_degree,
                                   denormal_free_d2(tiles.dtype), want_grad, torch.get_num_threads())
    loss = torch.tensor(float(per_patch.sum()), dtype=torch.float64)
    return loss, (torch.from_numpy(laplacian_s) if want_grad else None)
