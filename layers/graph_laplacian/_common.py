"""What every backend of GraphLaplacianLayer shares: input checks, the exemplars, the patch
tiling, the alpha l^2 tables and the one sequence of float operations that gives a d^2."""
import functools
import math

import torch

# ITU-R BT.601 luma weights in BGR order (OpenCV channel order, as the images are read).
LUMA_BGR = (0.114, 0.587, 0.299)


def denormal_free_d2(dtype):
    """Largest d^2 whose exp(-d^2) is still a normal number of ``dtype`` (87 for float32)."""
    return float(math.floor(-math.log(torch.finfo(dtype).tiny)))


def work_dtype(dtype):
    # float16 / bfloat16 would underflow exp(-d^2) and lose d^2 precision: compute in float32.
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def check_parameters(patch_size, alpha, w_left, w_curr, w_fine, min_degree):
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


def check_inputs(pred, left, curr, fine):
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


def alpha_l2_offsets(patch_size, alpha, dtype, device):
    """alpha * (dy^2 + dx^2) for dy, dx in [-(P-1), P-1], indexed [dy + P - 1, dx + P - 1].

    Every backend but the reference reads alpha * l^2 from this one table, so equal pairs round
    equally.
    """
    r = torch.arange(-(patch_size - 1), patch_size, device=device, dtype=dtype)
    l2 = r[:, None] ** 2 + r[None, :] ** 2
    return alpha * l2


@functools.lru_cache(maxsize=None)
def half_offsets(patch_size):
    """One (dy, dx) per unordered vertex pair direction, sorted by l^2 = dy^2 + dx^2 (a tuple:
    cached, read on every call)."""
    reach = patch_size - 1
    offsets = [(dy, dx) for dy in range(0, reach + 1) for dx in range(-reach, reach + 1) if dy > 0 or dx > 0]
    return tuple(sorted(offsets, key=lambda o: (o[0] ** 2 + o[1] ** 2, o)))


def half_offsets_alpha_l2(alpha_l2_table, patch_size):
    """half_offsets and their alpha * l^2 from the table (a tensor in the same order)."""
    p = patch_size
    offsets = half_offsets(p)
    index = torch.tensor([(dy + p - 1) * (2 * p - 1) + dx + p - 1 for dy, dx in offsets],
                         device=alpha_l2_table.device)
    return offsets, alpha_l2_table.reshape(-1).index_select(0, index)


def to_patches(x, patch_size):
    """B x C x H x W -> C x N x m (m = P^2 vertices, row-major), N = B * (H // P) * (W // P) patches.

    Patches are the non-overlapping tiles from the top-left corner, in (b, tile row, tile column)
    order; the pixels beyond the last whole tile are left out.
    """
    b, c, h, w = x.shape
    p = patch_size
    ny, nx = h // p, w // p
    x = x[:, :, : ny * p, : nx * p].reshape(b, c, ny, p, nx, p)
    return x.permute(1, 0, 2, 4, 3, 5).reshape(c, b * ny * nx, p * p)


def from_patches(g, shape, patch_size):
    """N x m -> B x 1 x H x W, zeros where the tiling left pixels out."""
    b, _, h, w = shape
    p = patch_size
    ny, nx = h // p, w // p
    full = g.new_zeros(b, 1, h, w)
    full[:, 0, : ny * p, : nx * p] = g.reshape(b, ny, nx, p, p).permute(0, 1, 3, 2, 4).reshape(b, ny * p, nx * p)
    return full


def pair_d2_(diff, alpha_l2):
    """d^2 for paired vertices from their exemplar differences, in place: 3 x ... -> ... (diff[0]).

    diff[k] = f_k(a) - f_k(b) (k = left, curr, fine) is consumed; the result is
    ((q_left + q_curr) + q_fine) + alpha * l^2 with q_k = diff[k]^2, in diff[0]'s memory. Every
    torch code path (near planes, dense rows, sweeps) calls this, and the numba loops spell out
    the same sequence, so the same pair gives the same bits.
    """
    diff.mul_(diff)
    d2 = diff[0]
    d2 += diff[1]
    d2 += diff[2]
    d2 += alpha_l2
    return d2
