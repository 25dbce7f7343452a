"""OpenCV's semi-global block matching (Hirschmueller, TPAMI 2008): the classical reference.

``sgbm_disparity(left, right)`` runs ``cv2.StereoSGBM`` with minDisparity 0 and
numDisparities = ``max_disparity`` rounded up to a multiple of 16 (OpenCV's requirement),
and returns the left view's POSITIVE disparity in pixels: OpenCV's fixed-point output
divided by 16 (it stores 4 fractional bits).

Invalid pixels - OpenCV's value (minDisparity - 1) x 16: failed uniqueness or left-right
check (disp12MaxDiff), removed speckles, and the left border of numDisparities columns where
the search range leaves the right image - are, by ``fill``:

    "nan"         NaN (the convention of ground truth: what evaluation treats as "no value")
    "background"  the smaller of the nearest valid disparities on the row
                  (``zole.baselines.fill.fill_background``), a dense map that the photometric
                  metrics (which warp every pixel) and EPE can use

Penalties follow the OpenCV documentation's recommendation for colour images:
P1 = 8 x 3 x block_size^2, P2 = 32 x 3 x block_size^2.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .checks import check_max_disparity, check_pair
from .fill import fill_background

__all__ = ["sgbm_disparity", "SGBM_MODES", "FILL_MODES", "SGBM_DISPARITY_SCALE"]

SGBM_DISPARITY_SCALE = 16.0  # cv2.StereoSGBM returns int16 disparity x 16
SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,          # 5 paths, single pass
    "hh": cv2.STEREO_SGBM_MODE_HH,              # 8 paths, full two-pass (Hirschmueller)
    "sgbm-3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}
FILL_MODES = ("nan", "background")


def sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disparity: int = 64,
                   block_size: int = 5, mode: str = "hh", fill: str = "nan",
                   uniqueness_ratio: int = 10, disp12_max_diff: int = 1,
                   speckle_window_size: int = 100, speckle_range: int = 2,
                   pre_filter_cap: int = 63) -> np.ndarray:
    """Positive float32 H x W disparity of the left view (module docstring).

    ``left``, ``right``: uint8 H x W x 3 BGR. ``mode``: a key of ``SGBM_MODES`` ("hh" by
    default: the full 8-path method; "sgbm-3way" is faster). ``fill``: "nan" or "background".
    The other arguments are cv2.StereoSGBM's (``disp12_max_diff`` = its left-right check in
    pixels; ``speckle_range`` is multiplied by 16 inside OpenCV).
    """
    check_pair(left, right, "sgbm_disparity")
    max_disparity = check_max_disparity(max_disparity, left.shape[1], "sgbm_disparity")
    if mode not in SGBM_MODES:
        raise ValueError(f"sgbm mode must be one of {', '.join(SGBM_MODES)}, got {mode!r}")
    if fill not in FILL_MODES:
        raise ValueError(f"fill must be one of {', '.join(FILL_MODES)}, got {fill!r}")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be odd and positive, got {block_size}")
    num_disparities = 16 * math.ceil(max_disparity / 16)
    channels = left.shape[2]
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * channels * block_size ** 2, P2=32 * channels * block_size ** 2,
        disp12MaxDiff=disp12_max_diff, preFilterCap=pre_filter_cap,
        uniquenessRatio=uniqueness_ratio, speckleWindowSize=speckle_window_size,
        speckleRange=speckle_range, mode=SGBM_MODES[mode])
    raw = matcher.compute(left, right)
    disparity = raw.astype(np.float32) / SGBM_DISPARITY_SCALE
    disparity[raw < 0] = np.nan  # invalid: (minDisparity - 1) x 16 = -16
    return fill_background(disparity) if fill == "background" else disparity
