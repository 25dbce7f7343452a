"""The classical matchers as batch predictors of ``zole.evaluation.evaluate``.

A batch predictor maps ``left``, ``right`` (float torch B x 3 x H x W, BGR 0..255) to the
positive disparity B x 1 x H x W (float32, CPU), as ``zole.evaluation.model_predictor`` does
for a network. ``pairwise_predictor`` turns any per-pair numpy function (uint8 H x W x 3 BGR
pair -> H x W disparity) into one.
"""
from __future__ import annotations

from typing import Callable, List

import numpy as np
import torch

from .ad_census import ad_census_disparity
from .sgbm import sgbm_disparity

__all__ = ["BASELINES", "baseline_predictor", "pairwise_predictor", "to_bgr_uint8"]

BASELINES = ("sgbm", "ad-census")


def to_bgr_uint8(batch: torch.Tensor, label: str = "images") -> List[np.ndarray]:
    """B x 3 x H x W float (0..255) -> B uint8 H x W x 3 BGR arrays (rounded, clipped)."""
    if not isinstance(batch, torch.Tensor) or batch.dim() != 4 or batch.shape[1] != 3:
        shape = tuple(batch.shape) if isinstance(batch, torch.Tensor) else type(batch).__name__
        raise ValueError(f"{label} must be a B x 3 x H x W tensor (BGR 0..255), got {shape}")
    images = batch.detach().cpu().float().clamp(0, 255).round().to(torch.uint8)
    return [np.ascontiguousarray(image) for image in images.permute(0, 2, 3, 1).numpy()]


def pairwise_predictor(disparity_fn: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Callable:
    """A batch predictor that calls ``disparity_fn(left, right) -> H x W`` on each pair."""

    def predict(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        lefts, rights = to_bgr_uint8(left, "left"), to_bgr_uint8(right, "right")
        maps = [np.asarray(disparity_fn(l, r), dtype=np.float32) for l, r in zip(lefts, rights)]
        for disparity, image in zip(maps, lefts):
            if disparity.shape != image.shape[:2]:
                raise ValueError(f"the predictor returned {disparity.shape} for an image of "
                                 f"{image.shape[:2]} (H x W)")
        return torch.from_numpy(np.stack(maps)[:, None])

    return predict


def baseline_predictor(name: str, **options) -> Callable:
    """Batch predictor of a classical matcher: ``"sgbm"`` (``sgbm_disparity``; ``fill``
    defaults to "background" here, because the photometric metrics need a disparity at every
    pixel) or ``"ad-census"`` (the dense disparity of ``ad_census_disparity``; its confidence
    is dropped). ``options`` go to the matcher (e.g. ``max_disparity=64``)."""
    if name == "sgbm":
        options.setdefault("fill", "background")
        return pairwise_predictor(lambda left, right: sgbm_disparity(left, right, **options))
    if name == "ad-census":
        return pairwise_predictor(
            lambda left, right: ad_census_disparity(left, right, **options)[0])
    raise ValueError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
