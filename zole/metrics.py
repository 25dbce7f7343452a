"""Evaluation metrics of the paper: disparity errors, and PSNR/SSIM of a synthesised left view.

Disparity metrics (FlyingThings3D-80 and KITTI, Tables 2 and 4 of the paper)
--------------------------------------------------------------------------
``pred`` and ``gt`` are POSITIVE disparities in pixels. Accepted layouts (numpy or torch, any
float dtype, CPU or CUDA), which must agree once read as N x H x W::

    H x W,  N x H x W,  N x 1 x H x W        (a torch B x 1 x H x W network output included)

A pixel is valid when its ground truth is finite (NaN marks invalid ground truth) and, if
``mask`` (same layout, bool or 0/1) is given, when the mask is set there. With err = |pred - gt|:

    epe            mean err                                     (end-point error, EPE)
    n_pixel_error  fraction of pixels with err > n              (n = 3: the paper's 3ER)
    d1_error       fraction with err > 3 px AND err > 5% |gt|   (KITTI 2015 D1)

Fractions are in 0..1 (multiply by 100 for the paper's percentages). By default errors are
pooled over every valid pixel of the batch; ``per_image=True`` gives instead the mean over the
images of each image's value, leaving out images without a valid pixel. When nothing is valid
the result is NaN, meaning "undefined: no pixel to evaluate" (never 0, which would read as a
perfect score). A non-finite prediction at a valid pixel counts as wrong for 3px/D1 and makes
the EPE NaN/inf, so a broken network cannot look good. All values are computed in float64.

Left-view synthesis and photometric metrics (smartphone validation, Section 5.1)
-----------------------------------------------------------------------------
``warp_right_to_left`` builds ``synthesized_left(x, y) = right(x - d(x, y), y)``, linear in x.
``psnr`` and ``ssim`` compare it with the real left view; ``photometric_metrics`` does all three,
the paper's criterion for keeping the best model. Images are BGR in 0..255 (or gray)::

    torch: B x C x H x W          numpy: H x W (gray), H x W x C, N x H x W x C

with masks B x 1 x H x W / B x H x W (torch) or H x W / N x H x W (numpy). PSNR and SSIM are
computed per image in float64 and averaged over the batch (``reduction="none"`` returns the
list of per-image values instead).
"""
from typing import Dict, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

Array = Union[np.ndarray, torch.Tensor]

# KITTI 2015 devkit: a pixel is a D1 outlier when its error exceeds BOTH thresholds.
D1_ABSOLUTE_PX = 3.0
D1_RELATIVE = 0.05
# The paper's 3ER: error greater than three pixels.
THREE_PIXEL = 3.0

# Wang, Bovik, Sheikh, Simoncelli, "Image quality assessment: from error visibility to
# structural similarity", TIP 2004, and their ssim_index.m: 11x11 Gaussian window of sigma 1.5
# (normalised to sum 1), C1 = (K1 L)^2, C2 = (K2 L)^2, 'valid' filtering, mean of the map.
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
PEAK_8BIT = 255.0


# -- layouts ---------------------------------------------------------------------------------
def _shape(x) -> str:
    return "x".join(str(s) for s in x.shape)


def _to_tensor(x, name: str, device=None, detach: bool = True) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach() if detach else x
    elif isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        raise ValueError(f"{name} must be a numpy array or a torch tensor, got {type(x).__name__}")
    return t if device is None else t.to(device)


def _device_of(*xs):
    """The device of the first torch argument (CPU when all are numpy)."""
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def _as_maps(x, name: str, device, detach: bool = True) -> torch.Tensor:
    """H x W, N x H x W or N x 1 x H x W  ->  N x H x W (disparities and masks)."""
    t = _to_tensor(x, name, device, detach)
    if t.dim() == 2:
        return t.unsqueeze(0)
    if t.dim() == 3:
        return t
    if t.dim() == 4 and t.shape[1] == 1:
        return t[:, 0]
    raise ValueError(f"{name} must be H x W, N x H x W or N x 1 x H x W, got {_shape(t)}")


def _as_images(x, name: str, device, detach: bool = True) -> torch.Tensor:
    """torch B x C x H x W; numpy H x W, H x W x C or N x H x W x C  ->  B x C x H x W."""
    t = _to_tensor(x, name, device, detach)
    if isinstance(x, torch.Tensor):
        if t.dim() != 4:
            raise ValueError(f"{name} must be a B x C x H x W tensor, got {_shape(t)}")
        return t
    if t.dim() == 2:
        return t[None, None]
    if t.dim() == 3:
        return t.permute(2, 0, 1).unsqueeze(0)
    if t.dim() == 4:
        return t.permute(0, 3, 1, 2)
    raise ValueError(f"{name} must be an H x W, H x W x C or N x H x W x C array, got {_shape(t)}")


def _image_mask(mask, images: torch.Tensor) -> torch.Tensor:
    """The mask as B x 1 x H x W bool, checked against B x C x H x W ``images``."""
    m = _as_maps(mask, "mask", images.device)
    b, _, h, w = images.shape
    if tuple(m.shape) != (b, h, w):
        raise ValueError(f"mask {_shape(m)} (as N x H x W) does not match images {b}x{h}x{w} "
                         f"(B x H x W)")
    return (m != 0).unsqueeze(1)


def _reduce_images(values: torch.Tensor, reduction: str):
    """Per-image values (B) -> mean over the images that have one (NaN = empty mask), or list."""
    if reduction == "none":
        return [float(v) for v in values.tolist()]
    if reduction == "mean":
        return float(torch.nanmean(values))
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


# -- disparity metrics -----------------------------------------------------------------------
def _errors(pred, gt, mask) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(|pred - gt|, |gt|, valid), each N x H x W, float64 / bool."""
    device = _device_of(pred, gt, mask)
    p = _as_maps(pred, "pred", device).to(torch.float64)
    g = _as_maps(gt, "gt", device).to(torch.float64)
    if p.shape != g.shape:
        raise ValueError(f"pred {_shape(p)} and gt {_shape(g)} (as N x H x W) differ in shape")
    valid = torch.isfinite(g)
    if mask is not None:
        m = _as_maps(mask, "mask", device)
        if m.shape != g.shape:
            raise ValueError(f"mask {_shape(m)} and gt {_shape(g)} (as N x H x W) differ in shape")
        valid &= m != 0
    return (p - g).abs(), g.abs(), valid


def _pixel_mean(values: torch.Tensor, valid: torch.Tensor, per_image: bool) -> float:
    """Mean of ``values`` over valid pixels: pooled over the batch, or mean of per-image means."""
    # where(), not values * valid: values is NaN wherever the ground truth is.
    values = torch.where(valid, values, torch.zeros_like(values))
    if not per_image:
        return float(values.sum() / valid.sum())  # 0 / 0 = NaN when nothing is valid
    per = values.flatten(1).sum(1) / valid.flatten(1).sum(1)
    return float(torch.nanmean(per))


def _wrong_n_pixel(err: torch.Tensor, n: float) -> torch.Tensor:
    # not (err <= n) rather than err > n: a NaN prediction is wrong, not right.
    return ~(err <= n)


def _wrong_d1(err: torch.Tensor, magnitude: torch.Tensor) -> torch.Tensor:
    return ~((err <= D1_ABSOLUTE_PX) | (err <= D1_RELATIVE * magnitude))


def epe(pred: Array, gt: Array, mask: Optional[Array] = None, per_image: bool = False) -> float:
    """End-point error: mean |pred - gt| in pixels over valid pixels (see the module docstring)."""
    err, _, valid = _errors(pred, gt, mask)
    return _pixel_mean(err, valid, per_image)


def n_pixel_error(pred: Array, gt: Array, n: float = THREE_PIXEL, mask: Optional[Array] = None,
                  per_image: bool = False) -> float:
    """Fraction (0..1) of valid pixels with |pred - gt| > n; n = 3 is the paper's 3ER."""
    err, _, valid = _errors(pred, gt, mask)
    return _pixel_mean(_wrong_n_pixel(err, n).to(torch.float64), valid, per_image)


def d1_error(pred: Array, gt: Array, mask: Optional[Array] = None,
             per_image: bool = False) -> float:
    """KITTI D1: fraction (0..1) of valid pixels with |err| > 3 px AND |err| > 0.05 |gt|.

    Both inequalities are strict (|err| = 5 at gt = 100 is correct), as in the KITTI devkit.
    """
    err, magnitude, valid = _errors(pred, gt, mask)
    return _pixel_mean(_wrong_d1(err, magnitude).to(torch.float64), valid, per_image)


def disparity_metrics(pred: Array, gt: Array, mask: Optional[Array] = None,
                      per_image: bool = False) -> Dict[str, float]:
    """{"epe", "3px", "d1", "valid_fraction"}: the three errors above (3px and d1 as fractions)
    and the fraction of all pixels that are valid (0.0 with NaN errors when none is)."""
    err, magnitude, valid = _errors(pred, gt, mask)
    wrong_3px = _wrong_n_pixel(err, THREE_PIXEL).to(torch.float64)
    wrong_d1 = _wrong_d1(err, magnitude).to(torch.float64)
    return {"epe": _pixel_mean(err, valid, per_image),
            "3px": _pixel_mean(wrong_3px, valid, per_image),
            "d1": _pixel_mean(wrong_d1, valid, per_image),
            "valid_fraction": float(valid.to(torch.float64).mean())}


# -- left-view synthesis ---------------------------------------------------------------------
def _warp_torch(right: torch.Tensor, disp: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """right B x C x H x W float, disp B x H x W (same dtype) -> (B x C x H x W, B x 1 x H x W)."""
    b, c, h, w = right.shape
    xs = torch.arange(w, device=right.device, dtype=right.dtype)
    source = xs - disp                                        # x - d(x, y), B x H x W
    inside = (source >= 0) & (source <= w - 1)
    # Border clamp: outside pixels repeat the first/last column (grid_sample 'border').
    source = source.clamp(0, w - 1)
    # An explicit gather keeps rows exact (grid_sample would re-derive y from [-1, 1]).
    x0 = source.floor().clamp(max=max(w - 2, 0))
    frac = (source - x0).unsqueeze(1)                         # B x 1 x H x W, in [0, 1]
    i0 = x0.long().unsqueeze(1).expand(b, c, h, w)
    i1 = (i0 + 1).clamp(max=w - 1)
    left = (1 - frac) * right.gather(3, i0) + frac * right.gather(3, i1)
    return left, inside.unsqueeze(1)


def warp_right_to_left(right: Array, disp: Array, return_mask: bool = False):
    """Synthesise the left view from the right view and the LEFT disparity (positive).

        synthesized_left[b, c, y, x] = right[b, c, y, x - disp[b, y, x]]

    linearly interpolated between the two columns around x - d (disparity is horizontal, so
    rows are never mixed). Pixels whose source x - d lies outside [0, W - 1] are invalid
    (mask False): their value is the border-clamped sample, right(clamp(x - d, 0, W - 1), y).

    torch: right B x C x H x W float in 0..255 (C = 3 for BGR), disp B x 1 x H x W or B x H x W
    on the same device; returns B x C x H x W of right's dtype (float32 for an integer tensor)
    and, with ``return_mask``, a B x 1 x H x W bool mask. Differentiable in right and, where the
    source is inside the image, in disp.
    numpy: right H x W x C (uint8 or float), H x W (gray) or N x H x W x C; disp H x W (N x H x W);
    returns float32 (float64 for float64 input) in right's layout and an H x W (N x H x W) mask.
    """
    if isinstance(right, torch.Tensor) != isinstance(disp, torch.Tensor):
        raise ValueError(f"right ({type(right).__name__}) and disp ({type(disp).__name__}) must "
                         f"both be numpy arrays or both torch tensors")
    if isinstance(right, torch.Tensor) and disp.device != right.device:
        raise ValueError(f"right is on {right.device} but disp is on {disp.device}")
    image = _as_images(right, "right", None, detach=False)
    if not image.is_floating_point():
        image = image.to(torch.float32)
    d = _as_maps(disp, "disp", None, detach=False)
    b, _, h, w = image.shape
    if tuple(d.shape) != (b, h, w):
        raise ValueError(f"disp {_shape(d)} (as B x H x W) does not match right {_shape(image)} "
                         f"(B x C x H x W)")
    d = d.to(image.dtype)
    if not bool(torch.isfinite(d).all()):
        raise ValueError(f"disp has {int((~torch.isfinite(d)).sum())} non-finite values; "
                         f"warping needs a disparity at every pixel")
    left, inside = _warp_torch(image, d)
    if isinstance(right, np.ndarray):
        left, inside = left.permute(0, 2, 3, 1).numpy(), inside[:, 0].numpy()
        if right.ndim == 2:
            left, inside = left[0, :, :, 0], inside[0]
        elif right.ndim == 3:
            left, inside = left[0], inside[0]
    return (left, inside) if return_mask else left


# -- PSNR and SSIM ---------------------------------------------------------------------------
def _image_pair(img, ref) -> Tuple[torch.Tensor, torch.Tensor]:
    """Both images as B x C x H x W float64 on the device of the first tensor argument."""
    device = _device_of(img, ref)
    x = _as_images(img, "img", device).to(torch.float64)
    y = _as_images(ref, "ref", device).to(torch.float64)
    if x.shape != y.shape:
        raise ValueError(f"img {_shape(x)} and ref {_shape(y)} (as B x C x H x W) differ in shape")
    return x, y


def _masked_image_mean(values: torch.Tensor, mask: Optional[torch.Tensor]) -> torch.Tensor:
    """B x K x H x W -> B: mean over K and the pixels where the B x 1 x H x W mask is set."""
    if mask is None:
        return values.flatten(1).mean(1)
    mask = mask.expand_as(values)
    total = torch.where(mask, values, torch.zeros_like(values)).flatten(1).sum(1)
    return total / mask.flatten(1).sum(1)  # NaN for an image whose mask is empty


def psnr(img: Array, ref: Array, mask: Optional[Array] = None, peak: float = PEAK_8BIT,
         reduction: str = "mean"):
    """Peak signal-to-noise ratio in dB, per image over all channels (and masked pixels):

        PSNR = 10 log10(peak^2 / MSE),   MSE = mean over c, y, x of (img - ref)^2

    Identical images give +inf (MSE = 0). Values are taken as given (no rounding or clipping
    of a synthesised float image). Batches: mean of the per-image PSNRs (an inf image makes the
    mean inf); images whose mask is empty are left out, NaN when all are; ``reduction="none"``
    returns the per-image list.
    """
    x, y = _image_pair(img, ref)
    m = None if mask is None else _image_mask(mask, x)
    mse = _masked_image_mean((x - y) ** 2, m)
    return _reduce_images(10.0 * torch.log10(peak ** 2 / mse), reduction)


def gaussian_window_1d(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA,
                       dtype=torch.float64, device=None) -> torch.Tensor:
    """Normalised 1-D Gaussian g (sum 1); outer(g, g) is MATLAB's fspecial('gaussian', size,
    sigma), since the 2-D kernel exp(-(u^2 + v^2) / 2 sigma^2) factorises."""
    u = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-u ** 2 / (2 * sigma ** 2))
    return g / g.sum()


def _filter_valid(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable 'valid' filtering of B x C x H x W by outer(g, g): B x C x (H-k+1) x (W-k+1)."""
    b, c, h, w = x.shape
    k = g.numel()
    planes = x.reshape(b * c, 1, h, w)
    planes = F.conv2d(planes, g.view(1, 1, 1, k))
    planes = F.conv2d(planes, g.view(1, 1, k, 1))
    return planes.reshape(b, c, h - k + 1, w - k + 1)


def _ssim_maps(x: torch.Tensor, y: torch.Tensor, peak: float) -> torch.Tensor:
    if min(x.shape[2:]) < SSIM_WINDOW:
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} pixels, "
                         f"got {_shape(x)}")
    g = gaussian_window_1d(device=x.device)
    c1, c2 = (SSIM_K1 * peak) ** 2, (SSIM_K2 * peak) ** 2
    mu_x, mu_y = _filter_valid(x, g), _filter_valid(y, g)
    var_x = _filter_valid(x * x, g) - mu_x ** 2
    var_y = _filter_valid(y * y, g) - mu_y ** 2
    cov = _filter_valid(x * y, g) - mu_x * mu_y
    return ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
            / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2)))


def ssim_map(img: Array, ref: Array, peak: float = PEAK_8BIT) -> torch.Tensor:
    """Per-channel SSIM maps, B x C x (H - 10) x (W - 10) float64 (Wang et al. 2004, eq. 13):

                (2 mu_x mu_y + C1) (2 sigma_xy + C2)
        SSIM = -----------------------------------------------,   C1 = (K1 L)^2, C2 = (K2 L)^2
               (mu_x^2 + mu_y^2 + C1) (sigma_x^2 + sigma_y^2 + C2)

    with Gaussian-weighted local moments (window 11, sigma 1.5) over windows lying entirely
    inside the image; map pixel (i, j) belongs to the window centred on image pixel (i+5, j+5).
    """
    return _ssim_maps(*_image_pair(img, ref), peak)


def ssim(img: Array, ref: Array, mask: Optional[Array] = None, peak: float = PEAK_8BIT,
         reduction: str = "mean"):
    """Mean SSIM (Wang et al. 2004, ``ssim_index.m`` with 'valid' filtering, L = ``peak``).

    For a colour (BGR) image the per-channel maps of ``ssim_map`` are averaged over channels,
    then the map is averaged over all its pixels, or with ``mask`` over the pixels whose window
    centre is masked-in. ssim(x, x) = 1, symmetric, at most 1. Batches: mean of the per-image
    values, images without a masked-in window centre left out (NaN when all are);
    ``reduction="none"`` returns the per-image list. Images must be at least 11 x 11.
    """
    x, y = _image_pair(img, ref)
    maps = _ssim_maps(x, y, peak)
    m = None
    if mask is not None:
        r = SSIM_WINDOW // 2
        m = _image_mask(mask, x)[:, :, r:x.shape[2] - r, r:x.shape[3] - r]
    return _reduce_images(_masked_image_mean(maps, m), reduction)


def photometric_metrics(left: Array, right: Array, disp: Array,
                        use_mask: bool = True) -> Dict[str, float]:
    """The paper's validation criterion (Section 5.1): {"psnr", "ssim", "valid_fraction"}, PSNR
    and SSIM (batch means) of the left view synthesised from ``right`` and the predicted LEFT
    disparity ``disp`` against the real ``left``.

    With ``use_mask`` the pixels whose source x - d falls outside the right image are left out
    of both (SSIM: windows centred on them, so a window centred inside but overlapping them
    still counts, as the SSIM mask rule says). "valid_fraction" is the fraction of pixels whose
    source is inside, whatever ``use_mask``: a disparity that pushes much of the view out of
    the image scores on few pixels. Layouts: as ``warp_right_to_left``; ``left`` in the layout
    of ``right``.
    """
    with torch.no_grad():
        synthesized, inside = warp_right_to_left(right, disp, return_mask=True)
    mask = inside if use_mask else None
    fraction = float(_as_maps(inside, "mask", None).to(torch.float64).mean())
    return {"psnr": psnr(synthesized, left, mask),
            "ssim": ssim(synthesized, left, mask),
            "valid_fraction": fraction}
