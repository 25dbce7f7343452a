"""Shared helpers of the zole.data tests."""
import cv2
import numpy as np
import pytest


def _match_error(left, right, disp, shift=0.0):
    """Mean |left(x, y) - right(x - d + shift, y)| over pixels with a finite disparity whose
    match lies inside the right image; the right view is sampled bilinearly (sub-pixel)."""
    height, width = disp.shape
    xs = np.broadcast_to(np.arange(width, dtype=np.float32)[None], (height, width))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(height, dtype=np.float32)[:, None],
                                              (height, width)))
    match_x = xs - disp + np.float32(shift)
    valid = np.isfinite(disp) & (match_x >= 0) & (match_x <= width - 1)
    warped = cv2.remap(right.astype(np.float32), np.where(valid, match_x, 0).astype(np.float32),
                       ys, cv2.INTER_LINEAR)
    error = np.abs(warped - left.astype(np.float32)).mean(axis=2)
    assert valid.mean() > 0.5, "too few pixels to compare"
    return float(error[valid].mean())


@pytest.fixture
def match_error():
    return _match_error
