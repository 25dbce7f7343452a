"""GraphLaplacianLayer: the graph Laplacian regulariser of Zoom and Learn (Pang et al., CVPR 2018).

The paper (Sec. 4.1 and 4.2) tiles the full-resolution disparity map into 20x20 patches and,
per patch, builds an epsilon-neighbourhood graph from K = 3 exemplar patches

    f_left = w_left * luma(left),   f_curr = w_curr * S(P; Theta(k)),   f_fine = w_fine * D

    d_ij^2 = sum_k (f_k(i) - f_k(j))^2 + alpha * l_ij^2      (paper eq. 2; l_ij = pixel distance)
    w_ij   = exp(-d_ij^2)  if d_ij <= eps  else 0             (no self-loops)
    L      = D - A                                             (D = diag(sum_j w_ij), A = [w_ij])

with eps chosen per patch as the smallest value that gives every vertex at least ``min_degree``
edges: eps^2 = max_i (d^2 from vertex i to its min_degree-th nearest other vertex). Ties at
d_ij = eps are edges. All comparisons are made on d^2 (d <= eps  <=>  d^2 <= eps^2).

Blobs (Caffe order)::

    bottom[0] pred  B x 1 x H x W  the network's full-resolution disparity s (the only input with a gradient)
    bottom[1] left  B x 3 x H x W  BGR in 0..255 (luma = 0.114 B + 0.587 G + 0.299 R), or B x 1 x H x W gray
    bottom[2] curr  B x 1 x H x W  the current prediction S(P; Theta(k))
    bottom[3] fine  B x 1 x H x W  the zoomed pseudo ground truth D
    top[0]    loss  scalar          (1 / n_patches) * sum_patches s^T L s

    gradient: d loss / d s = 2 L s / n_patches per patch, times top[0]'s diff; none to left/curr/fine.

Patches are non-overlapping ``patch_size`` x ``patch_size`` tiles from the top-left corner; the
rows and columns at the right and bottom edges that do not fill a whole patch are left out (they
get no loss and a zero gradient). A map smaller than one patch gives a loss of 0. The paper
averages over patches and weights the term by 1.5; the 1.5 is the caller's loss weight.

Three faces: ``graph_laplacian_loss`` (functional), ``GraphLaplacianFunction`` (hand-written
backward) and ``GraphLaplacianLayer`` (holds the parameters). ``graph_laplacian_reference`` builds
every dense L = D - A explicitly and is the slow, obviously-correct definition the fast path is
tested against.

How the fast path stays exact and fast (dense, a 6 x 640 x 640 batch is 6144 graphs of
400 x 400; see benchmarks/graph_laplacian_bench.py for the measured cost):

* On CPU, with numba installed, compiled loops (``_graph_laplacian_cpu``) build the graphs
  and L s in a few passes over each pair, with the exact eps^2, the edge rule and the d^2 bits
  described below. The torch sweeps that follow are the path on every other device (and on CPU
  without numba); tests run all of them against the reference.
* Layout: patches are the innermost dimension (4 x P x P x N); no m x m matrix is ever stored,
  and each unordered pair is visited once. Two sweeps visit the pairs, chosen per call by a
  cost model (the result is the same up to the rounding of sums):
  - offset by offset, (dy, dx) (760 offsets for P = 20), each step a long elementwise
    operation over the exact pairs of that offset in all patches: the way for many patches
    (the paper's 6 x 640 x 640 batch);
  - in windows: one step takes one row offset dy and every dx of it at once, for a chunk of
    patches, as 4 x (P - dy) x width x P x n pair slots read through a strided view of the
    planes with padded columns (padding f_left = +inf: d^2 = inf, never an edge). The partners'
    share of L s is a sum over a diagonal strided view of a zero-padded copy of w (s_a - s_b),
    not a scatter. About 10x fewer steps for more slots: the way for few patches (a CPU
    training crop), where per-operation overhead dominates.
* alpha * l^2 <= d^2, so an offset whose alpha * l^2 exceeds a patch's eps^2 has no edge in that
  patch. Patches are sorted by eps^2: each offset runs on the prefix of patches that can have
  edges, and each window group reaches only the offsets its first (largest) eps^2 allows. How
  patches are grouped and chunked is a speed choice; the pairs a window covers beyond a
  patch's own reach are masked like any non-edge.
* eps^2 is computed exactly, not estimated. Two vertices per patch with the lowest "soft degree"
  sum_j exp(-d_ij^2) over their 5 x 5 neighbourhood get an exact dense row (400 distances,
  partial selection by topk): their k-th distance is a lower bound b <= eps^2. A vertex that has
  >= k neighbours with d^2 <= b among its 5 x 5 neighbours has its k-th distance <= b and cannot
  raise the maximum; every other vertex gets a dense row too. The heuristics only decide how
  many rows are needed; no locality is assumed.
* exp(-d^2) with d^2 > d2_max = floor(-log(tiny)) (87 in float32, 708 in float64) is a denormal
  or 0: slow lanes that make exp ~50x slower on CPU. Edges are the pairs with
  d^2 <= min(eps^2, d2_max); d^2 is clamped to d2_max before exp (the clamped pairs are masked).
  Where eps^2 > d2_max ("saturated" patches) the exact eps^2 is not needed, and the pairs with
  d2_max < d^2 <= eps^2 get weight 0 instead of exp(-d^2) < 1.7e-38: an absolute change below
  1.7e-38 per pair (the reference keeps the exact values; tests compare the two).
* Every d^2 is computed by the same sequence of float operations, ((q_left + q_curr) + q_fine)
  + alpha * l^2 with q_k = (f_k(i) - f_k(j))^2, so the pair that defines eps^2 and every tie at
  eps^2 compare bit for bit.
* L s is accumulated in the same sweep and saved for the backward (the graphs are the costly
  part; they are built once).
"""
import functools
import math

import torch
from torch import nn

from . import _graph_laplacian_cpu

# ITU-R BT.601 luma weights in BGR order (OpenCV channel order, as the images are read).
LUMA_BGR = (0.114, 0.587, 0.299)

# Speed knobs only (results do not depend on them, up to the rounding of sums), tuned on the
# benchmark's synthetic scenes and on the shipped model's training crops:
# Chebyshev radius of the neighbourhood that certifies a vertex's k-th distance is within the
# bound of eps^2 (2: 5 x 5; about 1.5 % of the vertices then need a dense row), and the number of
# seed vertices per patch whose exact k-th distance gives that bound.
_NEAR_RADIUS = 2
_SEED_VERTICES = 2
# Patches per chunk of the eps^2 search: keeps its temporaries at a few MiB (peak memory low).
_CHUNK_PATCHES = 512
# Dense rows (vertices) per chunk when computing exact k-th nearest distances.
_CHUNK_ROWS = 1024
# Pair slots per plane in one window step of the sweep (1 MiB in float32). The cost model that
# picks the sweep and groups patches into windows, in units of the time of one pair slot of the
# offset sweep (measured on CPU): the fixed cost of a window step and of an offset step (Python
# and dispatch), and a window slot's cost (fewer passes per slot, but more slots).
_WINDOW_SLOTS = 1 << 18
_WINDOW_STEP_COST = 8000
_WINDOW_SLOT_COST = 0.75
_OFFSET_STEP_COST = 4600
# On CPU, the compiled loops of _graph_laplacian_cpu (numba) when numba is installed; the torch
# sweeps below otherwise, and on every other device.
_CPU_KERNELS = _graph_laplacian_cpu.available()


def _denormal_free_d2(dtype):
    """Largest d^2 whose exp(-d^2) is still a normal number of ``dtype`` (87 for float32)."""
    return float(math.floor(-math.log(torch.finfo(dtype).tiny)))


def _work_dtype(dtype):
    # float16 / bfloat16 would underflow exp(-d^2) and lose d^2 precision: compute in float32.
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree):
    if isinstance(patch_size, bool) or not isinstance(patch_size, int) or patch_size < 2:
        raise ValueError(f"GraphLaplacian: patch_size must be an int >= 2, got {patch_size!r}")
    vertices = patch_size * patch_size
    if isinstance(min_degree, bool) or not isinstance(min_degree, int) or not 1 <= min_degree < vertices:
        raise ValueError(
            f"GraphLaplacian: min_degree must be an int in [1, patch_size^2 - 1] = [1, {vertices - 1}], "
            f"got {min_degree!r}"
        )
    for name, value in (("alpha", alpha), ("w_left", w_left), ("w_curr", w_curr), ("w_fine", w_fine)):
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"GraphLaplacian: {name} must be a finite number, got {value!r}")
    if alpha < 0:
        raise ValueError(f"GraphLaplacian: alpha must be >= 0 (it weights a squared distance), got {alpha}")


def _check_inputs(pred, left, curr, fine):
    """Caffe's Reshape checks: shapes agree, channel counts are right, values are finite."""
    blobs = (("pred", pred), ("left", left), ("curr", curr), ("fine", fine))
    for name, blob in blobs:
        if not isinstance(blob, torch.Tensor):
            raise ValueError(f"GraphLaplacian: {name} must be a torch.Tensor, got {type(blob).__name__}")
        if blob.dim() != 4:
            raise ValueError(f"GraphLaplacian: {name} must be B x C x H x W, got shape {tuple(blob.shape)}")
        if not blob.is_floating_point():
            raise ValueError(f"GraphLaplacian: {name} must be a floating-point tensor, got {blob.dtype}")
        if blob.device != pred.device:
            raise ValueError(f"GraphLaplacian: {name} is on {blob.device} but pred is on {pred.device}")
    b, _, h, w = pred.shape
    for name, blob in blobs:
        if blob.shape[0] != b or blob.shape[2:] != pred.shape[2:]:
            raise ValueError(
                "GraphLaplacian: inputs must have the same batch and spatial size (B, H, W), got "
                + ", ".join(f"{n} {tuple(t.shape)}" for n, t in blobs)
            )
    for name, blob in (("pred", pred), ("curr", curr), ("fine", fine)):
        if blob.shape[1] != 1:
            raise ValueError(
                f"GraphLaplacian: {name} must have 1 channel (B x 1 x H x W), got shape {tuple(blob.shape)}"
            )
    if left.shape[1] not in (1, 3):
        raise ValueError(
            "GraphLaplacian: left must be B x 3 x H x W (BGR) or B x 1 x H x W (gray), "
            f"got shape {tuple(left.shape)}"
        )
    for name, blob in blobs:
        # min and max are NaN if any value is NaN and +-inf if any is infinite; one pass, no
        # bool temporaries (torch.isfinite(blob).all() is several times slower on CPU).
        if blob.numel() == 0:
            continue
        low, high = torch.aminmax(blob.detach())
        if not (math.isfinite(low.item()) and math.isfinite(high.item())):
            raise ValueError(
                f"GraphLaplacian: {name} contains NaN or inf; the graph needs finite exemplars and disparities"
            )


def exemplars(left, curr, fine, w_left, w_curr, w_fine, dtype):
    """The paper's exemplar maps f_left, f_curr, f_fine (each B x 1 x H x W, in ``dtype``).

    f_left = w_left * luma(left) for BGR input (luma = 0.114 B + 0.587 G + 0.299 R) or
    w_left * left for a gray image; f_curr = w_curr * curr; f_fine = w_fine * fine.
    """
    left = left.to(dtype)
    if left.shape[1] == 3:
        luma = LUMA_BGR[0] * left[:, 0:1] + LUMA_BGR[1] * left[:, 1:2] + LUMA_BGR[2] * left[:, 2:3]
    else:
        luma = left
    return w_left * luma, w_curr * curr.to(dtype), w_fine * fine.to(dtype)


def _alpha_l2_offsets(patch_size, alpha, dtype, device):
    """alpha * (dy^2 + dx^2) for dy, dx in [-(P-1), P-1], indexed [dy + P - 1, dx + P - 1].

    Every code path reads alpha * l^2 from this one table so equal pairs round equally.
    """
    r = torch.arange(-(patch_size - 1), patch_size, device=device, dtype=dtype)
    l2 = r[:, None] ** 2 + r[None, :] ** 2
    return alpha * l2


def _alpha_l2_dense(alpha_l2_offsets, patch_size):
    """m x m table of alpha * l_ij^2 (m = P^2, row-major vertex order) with +inf on the diagonal.

    The inf removes self-loops both from the k-th nearest selection and from the edges.
    """
    p = patch_size
    # table[(yi, xi), (yj, xj)] = offsets[yj - yi + p - 1, xj - xi + p - 1]: for each vertex i a
    # P x P window of the offsets table, read as a strided view (flipped back along i) and copied.
    offsets = alpha_l2_offsets.contiguous()
    s0, s1 = offsets.stride()
    windows = offsets.as_strided((p, p, p, p), (s0, s1, s0, s1))  # [p-1-yi, p-1-xi, yj, xj]
    table = windows.flip(0, 1).reshape(p * p, p * p)
    table.fill_diagonal_(float("inf"))
    return table


@functools.lru_cache(maxsize=None)
def _half_offsets(patch_size):
    """One (dy, dx) per unordered vertex pair direction, sorted by l^2 = dy^2 + dx^2 (a tuple:
    cached, read by the cost model on every call)."""
    reach = patch_size - 1
    offsets = [(dy, dx) for dy in range(0, reach + 1) for dx in range(-reach, reach + 1) if dy > 0 or dx > 0]
    return tuple(sorted(offsets, key=lambda o: (o[0] ** 2 + o[1] ** 2, o)))


def _half_offsets_alpha_l2(alpha_l2_offsets, patch_size):
    """_half_offsets and their alpha * l^2 from the table (a tensor in the same order)."""
    p = patch_size
    offsets = _half_offsets(p)
    index = torch.tensor([(dy + p - 1) * (2 * p - 1) + dx + p - 1 for dy, dx in offsets],
                         device=alpha_l2_offsets.device)
    return offsets, alpha_l2_offsets.reshape(-1).index_select(0, index)


def _pair_slices(patch_size, dy, dx):
    """Index slices (rows, cols) of the vertices a and b = a + (dy, dx) that lie in the patch."""
    p = patch_size
    rows_a, rows_b = slice(0, p - dy), slice(dy, p)
    if dx >= 0:
        cols_a, cols_b = slice(0, p - dx), slice(dx, p)
    else:
        cols_a, cols_b = slice(-dx, p), slice(0, p + dx)
    return (rows_a, cols_a), (rows_b, cols_b)


def _to_patches(x, patch_size):
    """B x C x H x W -> C x N x m (m = P^2 vertices, row-major), N = B * (H // P) * (W // P) patches.

    Patches are the non-overlapping tiles from the top-left corner, in (b, tile row, tile column)
    order; the pixels beyond the last whole tile are left out.
    """
    b, c, h, w = x.shape
    p = patch_size
    ny, nx = h // p, w // p
    x = x[:, :, : ny * p, : nx * p].reshape(b, c, ny, p, nx, p)
    return x.permute(1, 0, 2, 4, 3, 5).reshape(c, b * ny * nx, p * p)


def _from_patches(g, shape, patch_size):
    """N x m -> B x 1 x H x W, zeros where the tiling left pixels out."""
    b, _, h, w = shape
    p = patch_size
    ny, nx = h // p, w // p
    full = g.new_zeros(b, 1, h, w)
    full[:, 0, : ny * p, : nx * p] = g.reshape(b, ny, nx, p, p).permute(0, 1, 3, 2, 4).reshape(b, ny * p, nx * p)
    return full


def _patch_last(tiles, patch_size):
    """C x N x m -> C x P x P x N: the patch index innermost, so the pairs of one offset (dy, dx)
    are long contiguous runs and every elementwise operation vectorises over patches."""
    c, n, _ = tiles.shape
    return tiles.transpose(1, 2).contiguous().view(c, patch_size, patch_size, n)


def _pair_d2_(diff, alpha_l2):
    """d^2 for paired vertices from their exemplar differences, in place: 3 x ... -> ... (diff[0]).

    diff[k] = f_k(a) - f_k(b) (k = left, curr, fine) is consumed; the result is
    ((q_left + q_curr) + q_fine) + alpha * l^2 with q_k = diff[k]^2, in diff[0]'s memory. Every
    code path (near planes, dense rows, sweep) calls this, so the same pair gives the same bits.
    """
    diff.mul_(diff)
    d2 = diff[0]
    d2 += diff[1]
    d2 += diff[2]
    d2 += alpha_l2
    return d2


def _kth_nearest_rows(feats, patch_idx, vertex_idx, alpha_l2_dense, min_degree, bound=None):
    """Exact d^2 from each listed vertex to its min_degree-th nearest other vertex (dense rows).

    feats: 3 x N x m exemplars (patch-major); patch_idx, vertex_idx: V indices. With ``bound``
    (N values), rows that already have min_degree neighbours within their patch's bound return
    -inf instead (their k-th distance cannot exceed the bound), which skips their selection.
    Returns V values.
    """
    total = patch_idx.numel()
    kth = feats.new_full((total,), -float("inf"))
    m = feats.shape[2]
    chunk = max(1, min(_CHUNK_ROWS, total))
    # Buffers reused across chunks: fresh pages for every chunk cost as much as the arithmetic.
    rows_buf, al2_buf, within_buf = (feats.new_empty(c * chunk * m) for c in (3, 1, 1))
    for start in range(0, total, chunk):
        p = patch_idx[start : start + chunk]
        v = vertex_idx[start : start + chunk]
        k = p.numel()
        rows = torch.index_select(feats, 1, p, out=rows_buf[: 3 * k * m].view(3, k, m))  # 3 x V x m
        own = rows.gather(2, v.view(1, -1, 1).expand(3, -1, 1))  # 3 x V x 1
        al2 = torch.index_select(alpha_l2_dense, 0, v, out=al2_buf[: k * m].view(k, m))
        d2 = _pair_d2_(rows.sub_(own), al2)  # V x m, inf at the vertex itself
        if bound is None:
            todo = slice(None)
        else:
            within = torch.le(d2, bound.index_select(0, p)[:, None], out=within_buf[: k * m].view(k, m)).sum(dim=1)
            todo = torch.nonzero(within < min_degree).squeeze(1)
        # Partial selection: topk of k values costs far less than a full sort or kthvalue.
        kth[start : start + k][todo] = d2[todo].topk(min_degree, dim=1, largest=False, sorted=False).values.amax(dim=1)
    return kth


class _PairWindows:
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


def _epsilon2(feats, feats_rows, patch_size, alpha_l2_offsets, alpha_l2_dense, min_degree):
    """Exact eps^2 per patch: max over vertices of the min_degree-th nearest d^2.

    feats: 3 x P x P x N exemplars; feats_rows: the same as 3 x N x m. Returns N values.
    """
    p = patch_size
    n = feats.shape[-1]
    m = p * p
    d2_max = _denormal_free_d2(feats.dtype)
    reach = min(_NEAR_RADIUS, p - 1)
    near = _window_rows([reach] * (reach + 1))  # the (2 reach + 1)^2 neighbourhood, each pair once
    near_alpha_l2 = _rows_alpha_l2(near, alpha_l2_offsets, p)
    slots = _step_slots(near, p)
    eps2 = []
    for start in range(0, n, _CHUNK_PATCHES):
        f = feats[..., start : start + _CHUNK_PATCHES]
        nc = f.shape[-1]
        windows = _PairWindows(f, reach, 2 * reach + 1, slots)
        # d^2 to the spatial neighbours, and a soft degree sum_j exp(-d_ij^2) over them: vertices
        # with a low soft degree are the likely owners of the largest k-th nearest distance.
        # (Partners outside the patch have d^2 = inf and add exp(-d2_max): a ranking only.)
        planes = []
        soft_degree = f.new_zeros(p, p, nc)
        for (dy, dx0, width), al2 in zip(near, near_alpha_l2):
            d2 = _pair_d2_(windows.diff(dy, dx0, width), al2)
            planes.append(d2.clone())
            windows.accumulate(soft_degree, d2.clamp_(max=d2_max).neg_().exp_(), dy, dx0, width, 1)
        # Lower bound of eps^2: the exact k-th distance of the seed vertices.
        seeds = soft_degree.reshape(m, nc).t().topk(min(_SEED_VERTICES, m), dim=1, largest=False).indices  # nc x J
        patch_idx = torch.arange(start, start + nc, device=f.device).repeat_interleave(seeds.shape[1])
        bound = _kth_nearest_rows(feats_rows, patch_idx, seeds.reshape(-1), alpha_l2_dense, min_degree)
        bound = bound.reshape(nc, -1).amax(dim=1)
        # A vertex with >= k neighbours within the bound has its k-th distance <= bound: it cannot
        # raise the maximum. Only the others need their dense row. (Float masks: comparisons into
        # bool tensors are several times slower on CPU.)
        count = f.new_zeros(p, p, nc)
        for (dy, dx0, width), d2 in zip(near, planes):
            windows.accumulate(count, torch.le(d2, bound, out=d2), dy, dx0, width, 1)
        del planes, windows
        # Patches whose bound already reaches d2_max need no exact eps^2: the sweep treats every
        # pair beyond d2_max alike whatever eps is (see _laplacian_sweep).
        count[..., bound >= d2_max] = min_degree
        open_y, open_x, open_patch = torch.nonzero(count < min_degree, as_tuple=True)
        bound_all = f.new_zeros(n)
        bound_all[start : start + nc] = bound
        kth = _kth_nearest_rows(
            feats_rows, open_patch + start, open_y * p + open_x, alpha_l2_dense, min_degree, bound=bound_all
        )
        eps2.append(bound.scatter_reduce(0, open_patch, kth, reduce="amax"))
    return torch.cat(eps2)


def _window_extents(edge_limit, alpha_l2_offsets, patch_size):
    """extent[i, dy] = the largest dx >= 0 with alpha * l^2(dy, dx) <= edge_limit[i] (N x P, int).

    alpha * l^2 <= d^2, so a pair (dy, dx) with |dx| > extent[i, dy] has no edge in patch i.
    Read from the same table as every d^2, so the bound and the pairs' values agree bit for bit.
    """
    p = patch_size
    half = alpha_l2_offsets[p - 1 :, p - 1 :].contiguous()  # dy, dx >= 0; increasing along dx
    limits = edge_limit.reshape(1, -1).expand(p, -1).contiguous()
    return (torch.searchsorted(half, limits, right=True) - 1).t()


def _window_rows(extent):
    """(dy, dx0, width) of one patch group: at row offset dy the pairs dx = dx0 .. dx0 + width - 1
    (dx >= 1 for dy = 0, so that each unordered pair is visited once)."""
    rows = []
    for dy, reach in enumerate(extent):
        dx0 = 1 if dy == 0 else -reach
        if reach - dx0 + 1 > 0:
            rows.append((dy, dx0, reach - dx0 + 1))
    return rows


def _step_slots(rows, patch_size):
    """Pair slots per patch of the largest step of ``rows``: sizes the step buffer."""
    return max(((patch_size - dy) * width * patch_size for dy, _, width in rows), default=0)


def _patches_per_chunk(rows, patch_size):
    """Patches per chunk of a window group, so that a step fills about _WINDOW_SLOTS slots."""
    return max(1, _WINDOW_SLOTS // max(1, _step_slots(rows, patch_size)))


def _rows_alpha_l2(rows, alpha_l2_offsets, patch_size):
    """alpha * l^2 of each step's dx run, shaped width x 1 x 1 to broadcast over its slots."""
    p = patch_size
    return [alpha_l2_offsets[dy + p - 1, dx0 + p - 1 : dx0 + p - 1 + width].reshape(width, 1, 1)
            for dy, dx0, width in rows]


def _window_groups(extents, patch_size):
    """Contiguous ranges (start, stop, extent) of the limit-sorted patches swept with one window.

    A group uses its first (widest) patch's window; a window step costs _WINDOW_STEP_COST,
    and each of its slots _WINDOW_SLOT_COST. The split that minimises the total is found exactly
    over the runs of equal widest reach (at most patch_size of them). Returns (groups, cost).
    Speed only: the pairs outside a patch's own window are masked like any non-edge.
    """
    p = patch_size
    n = extents.shape[0]
    reach = extents[:, 0].tolist()  # the widest reach of a patch is at dy = 0
    heads = [i for i in range(n) if i == 0 or reach[i] != reach[i - 1]]
    bounds = heads + [n]
    head_extents = [extents[i].tolist() for i in heads]
    slots, steps, chunks = [], [], []
    for extent in head_extents:
        rows = _window_rows(extent)
        slots.append(sum((p - dy) * width * p for dy, _, width in rows))
        steps.append(len(rows))
        chunks.append(_patches_per_chunk(rows, p))
    runs = len(heads)
    best, split = [0.0] * (runs + 1), [runs] * (runs + 1)
    for i in range(runs - 1, -1, -1):
        if steps[i] == 0:  # this run and every later one (smaller limits) has no edge at all
            continue
        best[i], split[i] = min(
            (steps[i] * _WINDOW_STEP_COST * -(-(bounds[j] - bounds[i]) // chunks[i])
             + (bounds[j] - bounds[i]) * slots[i] * _WINDOW_SLOT_COST + best[j], j)
            for j in range(i + 1, runs + 1)
        )
    groups, i = [], 0
    while i < runs and steps[i]:
        groups.append((bounds[i], bounds[split[i]], head_extents[i]))
        i = split[i]
    return groups, best[0]


def _laplacian_sweep(planes, patch_size, alpha_l2_offsets, edge_limit, want_grad):
    """sum_patches s^T L s and (optionally) L s.

    planes: 4 x P x P x N = (f_left, f_curr, f_fine, s); edge_limit: N values min(eps^2, d2_max)
    in descending order, d2_max = the denormal limit. For each pair (a, b = a + (dy, dx)) with
    d^2 <= limit: w = exp(-d^2), loss += w (s_a - s_b)^2, (L s)_a += w (s_a - s_b),
    (L s)_b -= w (s_a - s_b).

    Two sweeps give the same result (up to the rounding of sums): offset by offset over exact
    pairs (_offset_sweep), or in windows of every dx of a dy (_window_sweep: far fewer steps,
    more slots). The cost model picks the cheaper for this call's limits.
    """
    p = patch_size
    groups, window_cost = _window_groups(_window_extents(edge_limit, alpha_l2_offsets, p), p)
    if _offset_cost(edge_limit, alpha_l2_offsets, p) < window_cost:
        return _offset_sweep(planes, p, alpha_l2_offsets, edge_limit, want_grad)
    return _window_sweep(planes, p, alpha_l2_offsets, edge_limit, groups, want_grad)


def _offset_cost(edge_limit, alpha_l2_offsets, patch_size):
    """The cost model's figure for _offset_sweep: its steps and exact pair slots."""
    p = patch_size
    offsets, al2 = _half_offsets_alpha_l2(alpha_l2_offsets, p)
    al2 = al2.to(device="cpu", dtype=edge_limit.dtype)
    pairs = torch.tensor([0] + [(p - dy) * (p - abs(dx)) for dy, dx in offsets]).cumsum(0)
    live = torch.searchsorted(al2, edge_limit.cpu(), right=True)  # al2 ascending (sorted by l^2)
    steps = sum(live[start].item() for start in range(0, live.numel(), _CHUNK_PATCHES))
    return steps * _OFFSET_STEP_COST + pairs[live].sum().item()


def _window_sweep(planes, patch_size, alpha_l2_offsets, edge_limit, groups, want_grad):
    """_laplacian_sweep in row-offset windows: the way for few patches (a training crop).

    One step handles every dx of one dy for a chunk of patches: 4 x (P - dy) x width x P x n
    pair slots, the pair partners read through a strided window over columns padded with
    f_left = +inf (d^2 = inf: never an edge). The partners' share of L s is gathered through a
    second strided view of a zero-padded copy of w (s_a - s_b): a sum, not a scatter.
    """
    p = patch_size
    n = planes.shape[-1]
    d2_max = _denormal_free_d2(planes.dtype)
    total = []
    laplacian_s = planes.new_zeros(p, p, n) if want_grad else None
    for start, stop, extent in groups:
        rows = _window_rows(extent)
        pad = extent[0]  # the widest reach: every |dx| of the group
        widest = max(width for _, _, width in rows)
        chunk = _patches_per_chunk(rows, p)
        alpha_l2 = _rows_alpha_l2(rows, alpha_l2_offsets, p)
        for c0 in range(start, stop, chunk):
            c1 = min(stop, c0 + chunk)
            windows = _PairWindows(planes[..., c0:c1], pad, widest, _step_slots(rows, p))
            limit = edge_limit[c0:c1]
            for (dy, dx0, width), al2 in zip(rows, alpha_l2):
                diff = windows.diff(dy, dx0, width)
                d2 = _pair_d2_(diff[:3], al2)  # in diff[0]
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


def _offset_sweep(planes, patch_size, alpha_l2_offsets, edge_limit, want_grad):
    """_laplacian_sweep one offset (dy, dx) at a time, over the exact pairs of that offset.

    Every step is a long elementwise operation over up to _CHUNK_PATCHES patches: the way for
    many patches, where the per-step overhead is amortised (see _window_sweep for few).
    """
    p = patch_size
    n = planes.shape[-1]
    d2_max = _denormal_free_d2(planes.dtype)
    half, al2 = _half_offsets_alpha_l2(alpha_l2_offsets, p)
    offsets = [(dy, dx, value) for (dy, dx), value in zip(half, al2.tolist())]
    limits = edge_limit.tolist()
    total = []
    laplacian_s = planes.new_empty(p, p, n) if want_grad else None
    chunk = min(n, _CHUNK_PATCHES)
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
            d2 = _pair_d2_(diff[:3], al2)  # in diff[0]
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


def _graph_laplacian_forward(
    pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, want_grad
):
    """Returns (loss, dloss/dpred) in the work dtype; dloss/dpred is None unless want_grad."""
    dtype = _work_dtype(pred.dtype)
    p = patch_size
    n = pred.shape[0] * (pred.shape[2] // p) * (pred.shape[3] // p)
    if n == 0:
        grad = torch.zeros(pred.shape, dtype=dtype, device=pred.device) if want_grad else None
        return pred.new_zeros((), dtype=dtype), grad
    f_left, f_curr, f_fine = exemplars(left, curr, fine, w_left, w_curr, w_fine, dtype)
    tiles = _to_patches(torch.cat([f_left, f_curr, f_fine, pred.detach().to(dtype)], dim=1), p)  # 4 x N x m
    alpha_l2_offsets = _alpha_l2_offsets(p, alpha, dtype, pred.device)
    if _CPU_KERNELS and pred.device.type == "cpu":
        per_patch, laplacian_s = _graph_laplacian_cpu.sweep(
            tiles, p, _half_offsets(p), alpha_l2_offsets, min_degree, _denormal_free_d2(dtype), want_grad,
            torch.get_num_threads(),
        )
        loss = torch.tensor(float(per_patch.sum()) / n, dtype=dtype)
        if not want_grad:
            return loss, None
        return loss, _from_patches(torch.from_numpy(laplacian_s).mul_(2.0 / n), pred.shape, p)
    alpha_l2_dense = _alpha_l2_dense(alpha_l2_offsets, p)
    eps2 = _epsilon2(_patch_last(tiles[:3], p), tiles[:3], p, alpha_l2_offsets, alpha_l2_dense, min_degree)
    d2_max = _denormal_free_d2(dtype)
    edge_limit, order = eps2.clamp(max=d2_max).sort(descending=True)
    # Sorting whole rows of the patch-major tiles is a fast gather; the sweep wants patch-last.
    planes = _patch_last(tiles.index_select(1, order), p)
    del tiles
    loss, laplacian_s = _laplacian_sweep(planes, p, alpha_l2_offsets, edge_limit, want_grad)
    loss = (loss / n).to(dtype)
    if not want_grad:
        return loss, None
    grad = torch.empty(n, p * p, dtype=dtype, device=pred.device)
    grad.index_copy_(0, order, laplacian_s.reshape(p * p, n).t())
    return loss, _from_patches(grad.mul_(2.0 / n), pred.shape, p)


class GraphLaplacianFunction(torch.autograd.Function):
    """loss = mean over patches of s^T L s; backward = 2 L s / n_patches * top_diff.

    L s is accumulated during the forward sweep (building the graphs is the costly part, so it is
    done once) and saved for the backward. left, curr and fine get no gradient.
    """

    @staticmethod
    def forward(ctx, pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree):
        _check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
        _check_inputs(pred, left, curr, fine)
        want_grad = ctx.needs_input_grad[0]
        loss, grad = _graph_laplacian_forward(
            pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, want_grad
        )
        if want_grad:
            ctx.save_for_backward(grad)
        return loss.to(pred.dtype)

    @staticmethod
    def backward(ctx, top_diff):
        (grad,) = ctx.saved_tensors
        # Caffe scales the bottom diff by the top diff (the loss weight).
        bottom_diff = (grad * top_diff.to(grad.dtype)).to(top_diff.dtype)
        return bottom_diff, None, None, None, None, None, None, None, None, None


def graph_laplacian_loss(
    pred, left, curr, fine, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4
):
    """Mean over patches of the graph Laplacian regulariser s^T L s (see the module docstring).

    pred, curr, fine: B x 1 x H x W; left: B x 3 x H x W BGR 0..255 or B x 1 x H x W gray.
    Returns a 0-dim tensor; only pred receives a gradient (2 L s / n_patches).
    """
    if torch.is_grad_enabled() and isinstance(pred, torch.Tensor) and pred.requires_grad:
        return GraphLaplacianFunction.apply(
            pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree
        )
    # No gradient wanted (inference, torch.no_grad()): skip accumulating L s. The Function
    # cannot tell by itself: its forward always runs with grad mode off.
    _check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
    _check_inputs(pred, left, curr, fine)
    loss, _ = _graph_laplacian_forward(
        pred, left, curr, fine, patch_size, alpha, w_left, w_curr, w_fine, min_degree, False
    )
    return loss.to(pred.dtype)


class GraphLaplacianLayer(nn.Module):
    """Caffe-style layer: bottoms (pred, left, curr, fine) -> top loss; parameters as in the paper.

    patch_size 20, alpha 0.2, w_left 0.3, w_curr 1.0, w_fine 0.8, min_degree 4 are the paper's
    values (REFERENCE.md, ZOLE table). The paper's loss weight 1.5 is applied by the caller.
    """

    def __init__(self, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4):
        super().__init__()
        _check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
        self.patch_size = patch_size
        self.alpha = alpha
        self.w_left = w_left
        self.w_curr = w_curr
        self.w_fine = w_fine
        self.min_degree = min_degree

    def forward(self, pred, left, curr, fine):
        return graph_laplacian_loss(
            pred, left, curr, fine,
            self.patch_size, self.alpha, self.w_left, self.w_curr, self.w_fine, self.min_degree,
        )

    def extra_repr(self):
        return (
            f"patch_size={self.patch_size}, alpha={self.alpha}, w_left={self.w_left}, w_curr={self.w_curr}, "
            f"w_fine={self.w_fine}, min_degree={self.min_degree}"
        )


def graph_laplacian_reference(
    pred, left, curr, fine, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4
):
    """Slow, obviously-correct definition: a Python loop over patches building each dense L = D - A.

    Differentiable by autograd (its gradient w.r.t. pred is 2 L s / n_patches). Same blobs and
    return value as ``graph_laplacian_loss``.
    """
    _check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
    _check_inputs(pred, left, curr, fine)
    dtype = _work_dtype(pred.dtype)
    f_left, f_curr, f_fine = exemplars(left, curr, fine, w_left, w_curr, w_fine, dtype)
    s_map = pred.to(dtype)
    p = patch_size
    b, _, h, w = pred.shape
    ys, xs = torch.meshgrid(torch.arange(p), torch.arange(p), indexing="ij")
    ys, xs = ys.reshape(-1).to(dtype), xs.reshape(-1).to(dtype)
    l2 = (ys[:, None] - ys[None, :]) ** 2 + (xs[:, None] - xs[None, :]) ** 2
    off_diagonal = ~torch.eye(p * p, dtype=torch.bool)
    total = s_map.new_zeros(())
    n = 0
    for bi in range(b):
        for y0 in range(0, h - p + 1, p):
            for x0 in range(0, w - p + 1, p):
                window = (bi, 0, slice(y0, y0 + p), slice(x0, x0 + p))
                f = [f_left[window].reshape(-1), f_curr[window].reshape(-1), f_fine[window].reshape(-1)]
                d2 = (f[0][:, None] - f[0][None, :]) ** 2
                d2 = d2 + (f[1][:, None] - f[1][None, :]) ** 2
                d2 = d2 + (f[2][:, None] - f[2][None, :]) ** 2
                d2 = d2 + alpha * l2.to(d2.device)
                # eps^2: for every vertex, the min_degree-th smallest d^2 to another vertex; the max.
                others = d2[off_diagonal.to(d2.device)].reshape(p * p, p * p - 1)
                eps2 = others.sort(dim=1).values[:, min_degree - 1].max()
                edges = (d2 <= eps2) & off_diagonal.to(d2.device)
                adjacency = torch.where(edges, torch.exp(-d2), torch.zeros_like(d2))
                laplacian = torch.diag(adjacency.sum(dim=1)) - adjacency
                s = s_map[window].reshape(-1)
                # L 1 = 0, so s^T L s = (s - c)^T L (s - c) for any c: centring keeps the quadratic
                # form from cancelling catastrophically in float32 (disparities of ~100 px).
                s = s - s.mean()
                total = total + s @ laplacian @ s
                n += 1
    if n == 0:
        return total * 0
    return (total / n).to(pred.dtype)
