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

* Layout: patches are the innermost dimension (4 x P x P x N), and the vertex pairs are visited
  offset by offset, (dy, dx) with each unordered pair once (760 offsets for P = 20). Every step
  is a long vectorised elementwise operation over all patches; no m x m matrix is ever stored.
* eps^2 is computed exactly, not estimated. Two vertices per patch with the lowest "soft degree"
  sum_j exp(-d_ij^2) over their 5 x 5 neighbourhood get an exact dense row (400 distances,
  partial selection by topk): their k-th distance is a lower bound b <= eps^2. A vertex that has
  >= k neighbours with d^2 <= b among its 5 x 5 neighbours has its k-th distance <= b and cannot
  raise the maximum; every other vertex gets a dense row too. The heuristics only decide how
  many rows are needed; no locality is assumed.
* alpha * l^2 <= d^2, so an offset whose alpha * l^2 exceeds a patch's eps^2 has no edge in that
  patch. Patches are sorted by eps^2 and each offset runs on the prefix that can have edges.
* exp(-d^2) with d^2 > d2_max = floor(-log(tiny)) (87 in float32, 708 in float64) is a denormal
  or 0: slow lanes that make exp ~50x slower on CPU. d^2 is clamped to d2_max before exp. Where
  eps^2 >= d2_max ("saturated" patches) the exact eps^2 is not needed and the pairs beyond d2_max
  get exp(-d2_max) instead of a smaller weight or 0: an absolute change below 1.7e-38 per pair
  (the reference keeps the exact values; tests compare the two). Elsewhere edges are masked by
  d^2 <= eps^2 exactly.
* Every d^2 is computed by the same sequence of float operations, ((q_left + q_curr) + q_fine)
  + alpha * l^2 with q_k = (f_k(i) - f_k(j))^2, so the pair that defines eps^2 and every tie at
  eps^2 compare bit for bit.
* L s is accumulated in the same sweep and saved for the backward (the graphs are the costly
  part; they are built once).
"""
import math

import torch
from torch import nn

# ITU-R BT.601 luma weights in BGR order (OpenCV channel order, as the images are read).
LUMA_BGR = (0.114, 0.587, 0.299)

# Speed knobs only (results do not depend on them), tuned on the benchmark's synthetic scenes:
# Chebyshev radius of the neighbourhood that certifies a vertex's k-th distance is within the
# bound of eps^2 (2: 5 x 5; about 1.5 % of the vertices then need a dense row), and the number of
# seed vertices per patch whose exact k-th distance gives that bound.
_NEAR_RADIUS = 2
_SEED_VERTICES = 2
# Patches per chunk: keeps each offset's temporaries at a few MiB (cache-sized, peak memory low).
_CHUNK_PATCHES = 512
# Dense rows (vertices) per chunk when computing exact k-th nearest distances.
_CHUNK_ROWS = 1024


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
    idx = torch.arange(p * p, device=alpha_l2_offsets.device)
    y, x = idx // p, idx % p
    table = alpha_l2_offsets[(y[None, :] - y[:, None]) + p - 1, (x[None, :] - x[:, None]) + p - 1]
    table.fill_diagonal_(float("inf"))
    return table


def _half_offsets(patch_size, max_chebyshev=None):
    """One (dy, dx) per unordered vertex pair direction, sorted by l^2 = dy^2 + dx^2."""
    reach = patch_size - 1 if max_chebyshev is None else min(max_chebyshev, patch_size - 1)
    offsets = [(dy, dx) for dy in range(0, reach + 1) for dx in range(-reach, reach + 1) if dy > 0 or dx > 0]
    return sorted(offsets, key=lambda o: (o[0] ** 2 + o[1] ** 2, o))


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
    out = [feats.new_empty(0)]
    for start in range(0, patch_idx.numel(), _CHUNK_ROWS):
        p = patch_idx[start : start + _CHUNK_ROWS]
        v = vertex_idx[start : start + _CHUNK_ROWS]
        rows = feats.index_select(1, p)  # 3 x V x m
        own = rows.gather(2, v.view(1, -1, 1).expand(3, -1, 1))  # 3 x V x 1
        d2 = _pair_d2_(rows.sub_(own), alpha_l2_dense.index_select(0, v))  # V x m, inf at the vertex itself
        kth = d2.new_full((d2.shape[0],), -float("inf"))
        if bound is None:
            todo = slice(None)
        else:
            within = torch.le(d2, bound.index_select(0, p)[:, None], out=torch.empty_like(d2)).sum(dim=1)
            todo = torch.nonzero(within < min_degree).squeeze(1)
        # Partial selection: topk of k values costs far less than a full sort or kthvalue.
        kth[todo] = d2[todo].topk(min_degree, dim=1, largest=False, sorted=False).values.amax(dim=1)
        out.append(kth)
    return torch.cat(out)


def _epsilon2(feats, feats_rows, patch_size, alpha_l2_offsets, alpha_l2_dense, min_degree):
    """Exact eps^2 per patch: max over vertices of the min_degree-th nearest d^2.

    feats: 3 x P x P x N exemplars; feats_rows: the same as 3 x N x m. Returns N values.
    """
    p = patch_size
    n = feats.shape[-1]
    m = p * p
    d2_max = _denormal_free_d2(feats.dtype)
    near = [(dy, dx, float(alpha_l2_offsets[dy + p - 1, dx + p - 1])) for dy, dx in _half_offsets(p, _NEAR_RADIUS)]
    eps2 = []
    for start in range(0, n, _CHUNK_PATCHES):
        f = feats[..., start : start + _CHUNK_PATCHES]
        nc = f.shape[-1]
        # d^2 to the spatial neighbours, and a soft degree sum_j exp(-d_ij^2) over them: vertices
        # with a low soft degree are the likely owners of the largest k-th nearest distance.
        planes = []
        soft_degree = f.new_zeros(p, p, nc)
        for dy, dx, al2 in near:
            (ra, ca), (rb, cb) = _pair_slices(p, dy, dx)
            d2 = _pair_d2_(f[:, ra, ca] - f[:, rb, cb], al2)
            planes.append(d2)
            weight = d2.clamp(max=d2_max).neg_().exp_()
            soft_degree[ra, ca].add_(weight)
            soft_degree[rb, cb].add_(weight)
        # Lower bound of eps^2: the exact k-th distance of the seed vertices.
        seeds = soft_degree.reshape(m, nc).t().topk(min(_SEED_VERTICES, m), dim=1, largest=False).indices  # nc x J
        patch_idx = torch.arange(start, start + nc, device=f.device).repeat_interleave(seeds.shape[1])
        bound = _kth_nearest_rows(feats_rows, patch_idx, seeds.reshape(-1), alpha_l2_dense, min_degree)
        bound = bound.reshape(nc, -1).amax(dim=1)
        # A vertex with >= k neighbours within the bound has its k-th distance <= bound: it cannot
        # raise the maximum. Only the others need their dense row. (Float masks: comparisons into
        # bool tensors are several times slower on CPU.)
        count = f.new_zeros(p, p, nc)
        for (dy, dx, _), d2 in zip(near, planes):
            (ra, ca), (rb, cb) = _pair_slices(p, dy, dx)
            inside = torch.le(d2, bound, out=d2)
            count[ra, ca].add_(inside)
            count[rb, cb].add_(inside)
        del planes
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


def _laplacian_sweep(planes, patch_size, alpha_l2_offsets, edge_limit, saturated, want_grad):
    """sum_patches s^T L s and (optionally) L s, visiting the vertex pairs offset by offset.

    planes: 4 x P x P x N = (f_left, f_curr, f_fine, s); edge_limit: N values min(eps^2, d2_max)
    in descending order, d2_max = the denormal limit; the first ``saturated`` patches have
    eps^2 >= d2_max. For each pair (a, b = a + (dy, dx)) with d^2 <= limit: w = exp(-d^2),
    loss += w (s_a - s_b)^2, (L s)_a += w (s_a - s_b), (L s)_b -= w (s_a - s_b).
    """
    p = patch_size
    n = planes.shape[-1]
    d2_max = _denormal_free_d2(planes.dtype)
    offsets = [(dy, dx, float(alpha_l2_offsets[dy + p - 1, dx + p - 1])) for dy, dx in _half_offsets(p)]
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
        chunk_saturated = min(max(saturated - start, 0), stop - start)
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
            sat = min(chunk_saturated, live)
            if sat < live:
                # Patches with eps^2 below d2_max: a pair is an edge iff d^2 <= eps^2 (ties are
                # edges). The float mask goes to diff[1], free now.
                mask = torch.le(d2[..., sat:], limit[sat:live], out=diff[1][..., sat:])
            # exp(-d^2) beyond d2_max is a denormal (slow, < 1.2e-38): clamp first. In saturated
            # patches this gives the pairs with d^2 > d2_max a weight of exp(-d2_max) instead of a
            # smaller one or 0 -- a change below 1.7e-38 per pair.
            weight = d2.clamp_(max=d2_max).neg_().exp_()
            if sat < live:
                weight[..., sat:].mul_(mask)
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
    alpha_l2_dense = _alpha_l2_dense(alpha_l2_offsets, p)
    eps2 = _epsilon2(_patch_last(tiles[:3], p), tiles[:3], p, alpha_l2_offsets, alpha_l2_dense, min_degree)
    d2_max = _denormal_free_d2(dtype)
    edge_limit, order = eps2.clamp(max=d2_max).sort(descending=True)
    saturated = int((edge_limit >= d2_max).sum())
    # Sorting whole rows of the patch-major tiles is a fast gather; the sweep wants patch-last.
    planes = _patch_last(tiles.index_select(1, order), p)
    del tiles
    loss, laplacian_s = _laplacian_sweep(planes, p, alpha_l2_offsets, edge_limit, saturated, want_grad)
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
