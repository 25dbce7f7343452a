"""Filling invalid disparities with the background value of their row."""
from __future__ import annotations

import numpy as np

__all__ = ["fill_background"]


def fill_background(disparity: np.ndarray) -> np.ndarray:
    """float32 H x W with every NaN replaced by the smaller of the nearest valid disparities
    to its left and right on the same row (one of them at the image borders; 0 on a row
    with none).

    The smaller one because most invalid pixels of a left-right checked map are occlusions,
    which belong to the farther (background) surface.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2:
        raise ValueError(f"fill_background expects an H x W disparity, got shape {disparity.shape}")
    valid = np.isfinite(disparity)
    rows, cols = disparity.shape
    columns = np.broadcast_to(np.arange(cols), (rows, cols))
    # index of the nearest valid pixel at or left of x (-1: none), and at or right of x (cols: none)
    left_index = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    right_index = np.minimum.accumulate(np.where(valid, columns, cols)[:, ::-1], axis=1)[:, ::-1]
    padded = np.concatenate([np.full((rows, 1), np.inf, np.float32),
                             np.where(valid, disparity, np.inf).astype(np.float32),
                             np.full((rows, 1), np.inf, np.float32)], axis=1)
    from_left = np.take_along_axis(padded, left_index + 1, axis=1)
    from_right = np.take_along_axis(padded, right_index + 1, axis=1)
    filled = np.minimum(from_left, from_right)
    filled[~np.isfinite(filled)] = 0.0
    return np.where(valid, disparity, filled).astype(np.float32)
