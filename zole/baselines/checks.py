"""Input checks shared by the classical matchers: a BGR uint8 pair and a disparity range."""
from __future__ import annotations

import numpy as np

__all__ = ["check_pair", "check_max_disparity"]


def check_pair(left: np.ndarray, right: np.ndarray, where: str) -> None:
    """Both views uint8 H x W x 3 BGR (as cv2.imread gives) of the same size."""
    for label, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 \
                or image.shape[2] != 3:
            kind = (f"{image.dtype} of shape {image.shape}" if isinstance(image, np.ndarray)
                    else type(image).__name__)
            raise ValueError(f"{where}: {label} must be a uint8 H x W x 3 BGR image, got {kind}")
    if left.shape != right.shape:
        raise ValueError(f"{where}: left {left.shape} and right {right.shape} must have the "
                         "same size")
    if left.shape[0] == 0 or left.shape[1] == 0:
        raise ValueError(f"{where}: empty images {left.shape}")


def check_max_disparity(max_disparity, width: int, where: str) -> int:
    """``max_disparity`` as an int in 1 .. width (the number of disparities searched)."""
    if isinstance(max_disparity, bool) or not isinstance(max_disparity, (int, np.integer)) \
            or not 1 <= max_disparity <= width:
        raise ValueError(f"{where}: max_disparity must be an integer in 1 .. {width} (the image "
                         f"width), got {max_disparity!r}")
    return int(max_disparity)
