"""``Rescale``: every pair of a dataset resized by one factor, as the deploy pipeline resizes.

The views are resampled as ``zole.zoom.resample`` resamples the pairs fed to the network
(Caffe's ``Resample``, linear, antialiased when shrinking) to round(s H) x round(s W) and
rounded back to uint8; a disparity map (``disp``, ``proxy``) is resampled the same way and
multiplied by the width ratio, so it stays in pixels of the new size. ``tools/train_zole.py
--target-scale`` uses it to train on the target pairs at the scale the network is tested at
(the paper feeds its 768 x 768 phone pairs at 1024 x 1024: 4/3).
"""
import math

import numpy as np

from zole.zoom import resample, zoomed_size

from .crops import CROPPED_KEYS
from .wrapper import DatasetWrapper


class Rescale(DatasetWrapper):
    """``dataset``'s samples with their per-pixel arrays resized by ``factor`` (> 0)."""

    def __init__(self, dataset, factor: float):
        super().__init__(dataset)
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"rescale factor must be > 0, got {factor!r}")
        self.factor = float(factor)

    def __getitem__(self, index: int) -> dict:
        sample = self.dataset[index]
        height, width = sample["left"].shape[:2]
        size = zoomed_size(height, width, self.factor)
        out = dict(sample)
        for key in CROPPED_KEYS:
            value = sample.get(key)
            if value is None:
                continue
            if value.ndim == 3:  # a view, H x W x 3: resampled channel-first
                planes = resample(np.ascontiguousarray(value.transpose(2, 0, 1), dtype=np.float32), size)
                planes = planes.transpose(1, 2, 0)
                out[key] = np.ascontiguousarray(np.clip(np.rint(planes), 0, 255).astype(value.dtype)
                                                if value.dtype == np.uint8 else planes)
            else:  # a disparity map: NaN spreads to its neighbours, as invalid pixels should
                out[key] = (resample(value.astype(np.float32), size) * np.float32(size[1] / width))
        return out
