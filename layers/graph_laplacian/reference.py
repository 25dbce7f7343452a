"""Backend "reference": the slow, obviously-correct definition every other backend is tested against."""
import torch

from ._common import check_inputs, check_parameters, exemplars, work_dtype


def graph_laplacian_reference(
    pred, left, curr, fine, patch_size=20, alpha=0.2, w_left=0.3, w_curr=1.0, w_fine=0.8, min_degree=4
):
    """A Python loop over patches building each dense L = D - A.

    Differentiable by autograd (its gradient w.r.t. pred is 2 L s / n_patches). Same blobs and
    return value as ``graph_laplacian_loss``.
    """
    check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree)
    check_inputs(pred, left, curr, fine)
    dtype = work_dtype(pred.dtype)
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
