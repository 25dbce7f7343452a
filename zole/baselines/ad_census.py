"""AD-Census: a classical stereo matcher with a left-right consistency confidence.

The classical reference of Tonioni et al., "Unsupervised Adaptation for Deep Stereo" (ICCV
2017), who fine-tune a deep stereo network on the disparities of AD-Census, weighted by a
confidence. They learn that confidence with CCNN, which needs ground truth we do not have;
here the confidence is the LEFT-RIGHT CONSISTENCY CHECK instead (1 = the left and right
disparity maps agree, 0 = they do not), the classical stand-in for it.

Pipeline (after Mei et al., "On building an accurate stereo matching system on graphics
hardware", ICCV workshops 2011), for a BGR pair of H x W and disparities d = 0 .. D - 1::

    C_AD(y, x, d)     = mean over B, G, R of |I_L(y, x) - I_R(y, x - d)|
    census(y, x)      = bit string of [I(y + v, x + u) < I(y, x)] over a window of
                        7 rows x 9 columns without its centre (grey levels): 62 bits
    C_census(y, x, d) = Hamming(census_L(y, x), census_R(y, x - d))
    C(y, x, d)        = rho(C_census, lambda_census) + rho(C_AD, lambda_ad),
                        rho(c, lambda) = 1 - exp(-c / lambda)                   (0 .. 2)

    aggregation       = box mean over aggregation x aggregation pixels (Mei et al. use
                        cross-based regions; a box keeps it vectorised), then a 4-path
                        semi-global scanline optimisation (Hirschmueller 2008) along
                        +x, -x, +y, -y, each path r:
        L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d +- 1) + P1,
                                  min_k L_r(p - r, k) + P2) - min_k L_r(p - r, k)
                        with P1, P2 divided by ``edge_penalty_divisor`` where the grey level
                        of the reference image changes by more than ``edge_threshold``
                        between p - r and p (disparity may jump at image edges); S = mean of
                        the four L_r
    disparity         = argmin_d S (winner takes all), refined by the parabola through the
                        costs at d - 1, d, d + 1:  d* = d + (S- - S+) / (2 (S- - 2 S + S+))
    confidence        = 1 where |d_L(x) - d_R(x - round(d_L(x)))| <= lr_threshold, else 0
                        (and 0 where x - round(d_L) falls outside the right image)

Matches that leave the other image (x - d < 0) get the largest raw cost, 2. The right-view
disparity d_R comes from the right-view cost C_R(y, x, d) = C(y, x + d, d) (the same matches
seen from the right), aggregated the same way with the right image's edges. A 3 x 3 median
of both maps (``median``) removes isolated WTA outliers before the check, as most AD-Census
systems do.

Everything is numpy/OpenCV, vectorised over the image and the disparities: the only Python
loops run over the D disparities (raw cost) and over the scanlines (H or W steps per path).
``census_transform_reference`` and ``scanline_reference`` are slow, obviously correct loops
the tests compare the fast code with.
"""
from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np

from .checks import check_pair, check_max_disparity

__all__ = ["ad_census_disparity", "ad_census_cost", "census_transform",
           "census_transform_reference", "aggregate_cost", "scanline_optimisation",
           "scanline_reference", "winner_takes_all", "left_right_consistency",
           "MAX_RAW_COST"]

# rho(C_census) + rho(C_AD) is below 2; a match outside the other image costs exactly that.
MAX_RAW_COST = 2.0
_CENSUS_BITS = 64  # the census string is packed into one uint64 per pixel


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.int16)


def _check_window(window: Tuple[int, int]) -> Tuple[int, int]:
    height, width = int(window[0]), int(window[1])
    if height < 1 or width < 1 or height % 2 == 0 or width % 2 == 0:
        raise ValueError(f"census window must be odd positive (height, width), got {window}")
    if height * width - 1 > _CENSUS_BITS:
        raise ValueError(f"census window {height} x {width} needs {height * width - 1} bits; "
                         f"at most {_CENSUS_BITS} fit (7 x 9, height x width, is the usual size)")
    return height, width


def census_transform(grey: np.ndarray, window: Tuple[int, int] = (7, 9)) -> np.ndarray:
    """uint64 H x W census codes of an integer H x W grey image.

    Bit k (offsets (v, u) in row-major order, the centre skipped) is set when
    grey(y + v, x + u) < grey(y, x); the image is extended by replicating its border.
    """
    height, width = _check_window(window)
    rows, cols = grey.shape
    pad_y, pad_x = height // 2, width // 2
    padded = np.pad(grey, ((pad_y, pad_y), (pad_x, pad_x)), mode="edge")
    codes = np.zeros((rows, cols), dtype=np.uint64)
    bit = 0
    for v in range(height):
        for u in range(width):
            if v == pad_y and u == pad_x:
                continue
            neighbour = padded[v:v + rows, u:u + cols]
            codes |= (neighbour < grey).astype(np.uint64) << np.uint64(bit)
            bit += 1
    return codes


def census_transform_reference(grey: np.ndarray, window: Tuple[int, int] = (7, 9)) -> np.ndarray:
    """``census_transform`` by explicit loops over pixels and offsets (for tests)."""
    height, width = _check_window(window)
    rows, cols = grey.shape
    codes = np.zeros((rows, cols), dtype=np.uint64)
    for y in range(rows):
        for x in range(cols):
            code, bit = 0, 0
            for v in range(-(height // 2), height // 2 + 1):
                for u in range(-(width // 2), width // 2 + 1):
                    if v == 0 and u == 0:
                        continue
                    yy = min(max(y + v, 0), rows - 1)
                    xx = min(max(x + u, 0), cols - 1)
                    if grey[yy, xx] < grey[y, x]:
                        code |= 1 << bit
                    bit += 1
            codes[y, x] = code
    return codes


def ad_census_cost(left: np.ndarray, right: np.ndarray, max_disparity: int = 64,
                   census_window: Tuple[int, int] = (7, 9), lambda_ad: float = 10.0,
                   lambda_census: float = 30.0) -> Tuple[np.ndarray, np.ndarray]:
    """Raw AD-Census cost volumes ``(C_L, C_R)`` of both views, float32 H x W x D each
    (module docstring): C_L(y, x, d) compares left x with right x - d, C_R(y, x, d) =
    C_L(y, x + d, d) right x with left x + d. Entries whose match leaves the other image are
    ``MAX_RAW_COST``.

    ``left``, ``right``: uint8 H x W x 3 BGR. ``lambda_ad`` = 10 and ``lambda_census`` = 30
    are Mei et al.'s values.
    """
    check_pair(left, right, "ad_census_cost")
    max_disparity = check_max_disparity(max_disparity, left.shape[1], "ad_census_cost")
    rows, cols = left.shape[:2]
    census_left = census_transform(_grey(left), census_window)
    census_right = census_transform(_grey(right), census_window)
    # Planar colour (C x H x W) and planar volumes (D x H x W), transposed once at the end:
    # per-disparity work then runs on contiguous rows, several times faster than H x W x C.
    colour_left = np.moveaxis(left, 2, 0).astype(np.int16)
    colour_right = np.moveaxis(right, 2, 0).astype(np.int16)
    channels = left.shape[2]
    # Both terms take integer values (a Hamming distance 0..64, a sum of |differences|
    # 0..3 x 255), so rho is a table lookup rather than an exp per pixel and disparity.
    rho_census = (1.0 - np.exp(-np.arange(_CENSUS_BITS + 1) / lambda_census)).astype(np.float32)
    rho_ad = 1.0 - np.exp(-np.arange(255 * channels + 1) / (channels * lambda_ad))
    rho_ad = rho_ad.astype(np.float32)
    planes_left = np.full((max_disparity, rows, cols), MAX_RAW_COST, dtype=np.float32)
    planes_right = np.full((max_disparity, rows, cols), MAX_RAW_COST, dtype=np.float32)
    for d in range(max_disparity):
        # left pixel x matches right pixel x - d: columns d.. of the left, ..W-d of the right
        absolute = np.abs(colour_left[0, :, d:] - colour_right[0, :, :cols - d])
        for channel in range(1, channels):
            absolute += np.abs(colour_left[channel, :, d:] - colour_right[channel, :, :cols - d])
        hamming = np.bitwise_count(census_left[:, d:] ^ census_right[:, :cols - d])
        cost = rho_census[hamming] + rho_ad[absolute]
        planes_left[d, :, d:] = planes_right[d, :, :cols - d] = cost
    return (np.ascontiguousarray(planes_left.transpose(1, 2, 0)),
            np.ascontiguousarray(planes_right.transpose(1, 2, 0)))


def _box_mean(cost: np.ndarray, size: int) -> np.ndarray:
    if size <= 1:
        return cost
    out = np.empty_like(cost)
    # OpenCV filters at most 512 channels at once (CV_CN_MAX).
    for start in range(0, cost.shape[2], 512):
        chunk = np.ascontiguousarray(cost[:, :, start:start + 512])
        filtered = cv2.boxFilter(chunk, -1, (size, size), normalize=True,
                                 borderType=cv2.BORDER_REPLICATE)
        out[:, :, start:start + 512] = filtered.reshape(chunk.shape)
    return out


def scanline_optimisation(cost: np.ndarray, p1, p2) -> np.ndarray:
    """One semi-global path along axis 0, forward: L(0) = C(0), then for i >= 1

        L(i, m, d) = C(i, m, d) + min(L(i-1, m, d), L(i-1, m, d +- 1) + P1(i, m),
                                      min_k L(i-1, m, k) + P2(i, m)) - min_k L(i-1, m, k)

    ``cost``: float32 N x M x D; ``p1``, ``p2``: scalars or N x M arrays (the penalty of the
    step from i - 1 to i; row 0 unused). Returns L, float32 N x M x D.
    """
    steps, count, _ = cost.shape
    p1 = np.broadcast_to(np.asarray(p1, dtype=np.float32), (steps, count))[..., None]
    p2 = np.broadcast_to(np.asarray(p2, dtype=np.float32), (steps, count))[..., None]
    path = np.empty_like(cost)
    path[0] = cost[0]
    best, step = np.empty_like(cost[0]), np.empty_like(cost[0])
    previous_min = np.empty((count, 1), dtype=np.float32)
    for i in range(1, steps):
        previous = path[i - 1]
        np.min(previous, axis=1, keepdims=True, out=previous_min)
        np.minimum(previous, previous_min + p2[i], out=best)
        np.add(previous, p1[i], out=step)
        np.minimum(best[:, 1:], step[:, :-1], out=best[:, 1:])    # from d - 1
        np.minimum(best[:, :-1], step[:, 1:], out=best[:, :-1])   # from d + 1
        best -= previous_min
        np.add(cost[i], best, out=path[i])
    return path


def scanline_reference(cost: np.ndarray, p1, p2) -> np.ndarray:
    """``scanline_optimisation`` by explicit loops (for tests)."""
    steps, count, depth = cost.shape
    p1 = np.broadcast_to(np.asarray(p1, dtype=np.float64), (steps, count))
    p2 = np.broadcast_to(np.asarray(p2, dtype=np.float64), (steps, count))
    path = np.zeros(cost.shape, dtype=np.float64)
    path[0] = cost[0]
    for i in range(1, steps):
        for m in range(count):
            previous = path[i - 1, m]
            low = previous.min()
            for d in range(depth):
                options = [previous[d], low + p2[i, m]]
                if d > 0:
                    options.append(previous[d - 1] + p1[i, m])
                if d < depth - 1:
                    options.append(previous[d + 1] + p1[i, m])
                path[i, m, d] = cost[i, m, d] + min(options) - low
    return path.astype(np.float32)


def _edge_penalties(grey: np.ndarray, p1: float, p2: float, threshold: float,
                    divisor: float) -> Tuple[np.ndarray, np.ndarray]:
    """P1, P2 (N x M) of the steps i - 1 -> i along axis 0 of ``grey``, divided by ``divisor``
    where the grey level changes by more than ``threshold``; row 0 (no step) keeps P1, P2."""
    change = np.zeros(grey.shape, dtype=np.float32)
    change[1:] = np.abs(np.diff(grey.astype(np.float32), axis=0))
    scale = np.where(change > threshold, 1.0 / divisor, 1.0).astype(np.float32)
    return p1 * scale, p2 * scale


def _paths_along_axis0(volume: np.ndarray, grey: np.ndarray, p1: float, p2: float,
                       threshold: float, divisor: float) -> np.ndarray:
    """Sum of the forward and backward scanline paths along axis 0."""
    total = None
    for flip in (slice(None), slice(None, None, -1)):
        # A reversed view walks backwards without copying; the penalties follow the walk.
        pen1, pen2 = _edge_penalties(grey[flip], p1, p2, threshold, divisor)
        path = scanline_optimisation(volume[flip], pen1, pen2)[flip]
        total = path if total is None else total + path
    return total


def aggregate_cost(cost: np.ndarray, grey: np.ndarray, aggregation: int = 5, p1: float = 0.5,
                   p2: float = 2.0, edge_threshold: float = 15.0,
                   edge_penalty_divisor: float = 4.0) -> np.ndarray:
    """Box mean over ``aggregation`` x ``aggregation`` pixels, then the mean of the four
    scanline paths +x, -x, +y, -y (``scanline_optimisation``); ``grey`` is the reference
    view's grey image (edges lower the penalties). float32 H x W x D.

    Defaults: P1 = 0.5 and P2 = 2 in units of the raw cost (0 .. 2), a quarter of them across
    grey-level steps above 15 (Mei et al. divide by 4 and 10 with a threshold of 15).
    """
    boxed = _box_mean(cost, aggregation)
    penalties = (p1, p2, edge_threshold, edge_penalty_divisor)
    vertical = _paths_along_axis0(boxed, grey, *penalties)
    # scanline_optimisation walks along axis 0: the x paths run on the W x H x D transpose.
    across = np.ascontiguousarray(boxed.transpose(1, 0, 2))
    horizontal = _paths_along_axis0(across, np.ascontiguousarray(grey.T), *penalties)
    vertical += horizontal.transpose(1, 0, 2)
    return vertical / 4.0


def winner_takes_all(cost: np.ndarray) -> np.ndarray:
    """argmin_d cost with parabola sub-pixel refinement, float32 H x W (module docstring).

    The refinement is skipped at d = 0 and d = D - 1 and where the parabola is not convex;
    its offset is clipped to [-0.5, 0.5].
    """
    depth = cost.shape[2]
    best = cost.argmin(axis=2)
    disparity = best.astype(np.float32)
    inner = (best > 0) & (best < depth - 1)
    index = np.clip(best, 1, max(depth - 2, 1))[..., None]
    if depth >= 3:
        below = np.take_along_axis(cost, index - 1, axis=2)[..., 0]
        centre = np.take_along_axis(cost, index, axis=2)[..., 0]
        above = np.take_along_axis(cost, index + 1, axis=2)[..., 0]
        curvature = below - 2.0 * centre + above
        convex = inner & (curvature > 1e-12)
        offset = np.where(convex, (below - above) / (2.0 * np.where(convex, curvature, 1.0)), 0.0)
        disparity += np.clip(offset, -0.5, 0.5).astype(np.float32)
    return disparity


def left_right_consistency(disparity_left: np.ndarray, disparity_right: np.ndarray,
                           threshold: float = 1.0) -> np.ndarray:
    """bool H x W: |d_L(y, x) - d_R(y, x - round(d_L(y, x)))| <= ``threshold``.

    ``disparity_left`` is the left view's positive disparity (left x matches right x - d),
    ``disparity_right`` the right view's (right x matches left x + d). Pixels whose match
    falls outside the right image, or with a non-finite disparity, are inconsistent.
    """
    if disparity_left.shape != disparity_right.shape or disparity_left.ndim != 2:
        raise ValueError(f"left_right_consistency needs two H x W maps of the same size, got "
                         f"{disparity_left.shape} and {disparity_right.shape}")
    cols = disparity_left.shape[1]
    finite = np.isfinite(disparity_left)
    shift = np.round(np.where(finite, disparity_left, 0)).astype(np.int64)
    target = np.arange(cols)[None, :] - shift
    inside = finite & (target >= 0) & (target < cols)
    matched = np.take_along_axis(disparity_right, np.clip(target, 0, cols - 1), axis=1)
    with np.errstate(invalid="ignore"):
        agree = np.abs(disparity_left - matched) <= threshold
    return inside & agree


def ad_census_disparity(left: np.ndarray, right: np.ndarray, max_disparity: int = 64,
                        census_window: Tuple[int, int] = (7, 9), lambda_ad: float = 10.0,
                        lambda_census: float = 30.0, aggregation: int = 5, p1: float = 0.5,
                        p2: float = 2.0, edge_threshold: float = 15.0,
                        edge_penalty_divisor: float = 4.0, median: int = 3,
                        lr_threshold: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """``(disparity, confidence)`` of the left view, both float32 H x W.

    ``left``, ``right``: uint8 H x W x 3 BGR of the same size. ``disparity``: positive, dense
    (every pixel has the WTA value, in 0 .. max_disparity - 1). ``confidence``: 1.0 where the
    left-right check passes, 0.0 elsewhere (occlusions, mismatches, the left border where the
    match leaves the right image) - the weight of a Tonioni-style adaptation. See the module
    docstring for the parameters; ``median`` is 3 or 5 (OpenCV's float median), 0 or 1 = off.
    """
    check_pair(left, right, "ad_census_disparity")
    if median not in (0, 1, 3, 5):
        raise ValueError(f"median must be 0, 1, 3 or 5 (OpenCV float median sizes), got {median}")
    cost_left, cost_right = ad_census_cost(left, right, max_disparity, census_window, lambda_ad,
                                           lambda_census)
    options = dict(aggregation=aggregation, p1=p1, p2=p2, edge_threshold=edge_threshold,
                   edge_penalty_divisor=edge_penalty_divisor)
    disparity_left = winner_takes_all(aggregate_cost(cost_left, _grey(left), **options))
    disparity_right = winner_takes_all(aggregate_cost(cost_right, _grey(right), **options))
    if median > 1:
        disparity_left = cv2.medianBlur(disparity_left, median)
        disparity_right = cv2.medianBlur(disparity_right, median)
    confidence = left_right_consistency(disparity_left, disparity_right, lr_threshold)
    return disparity_left, confidence.astype(np.float32)
