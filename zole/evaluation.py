"""Evaluation of a model on a dataset: the metrics each dataset allows.

``evaluate(predict_fn, dataset, ground_truth=None)`` runs the deploy pipeline on every pair
and reports the photometric criterion of the paper (PSNR and SSIM of the left image
synthesised from the right image and the predicted disparity) and, where ground truth
exists, EPE, 3-px error and KITTI D1 pooled over valid pixels.
"""
from __future__ import annotations

import math
from typing import Callable, Dict, Optional

import numpy as np
import torch

from zole.data import collate_stereo
from zole.inference import predict_tensor, resample
from zole.metrics import disparity_metrics, photometric_metrics

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None


def model_predictor(model, zoom: float = 1.0, resolution=None, device=None,
                    scale: float = 1.0) -> Callable:
    """A batch predictor (B x 3 x H x W 0..255 -> B x 1 x H x W positive) for a torch model;
    ``resolution`` (H, W) feeds the network at that size (the paper tests phones at 1024 x 1024),
    ``scale`` at round(scale H) x round(scale W) of each batch's own size (1024 / 768 = 4/3 for
    the paper's pairs), both then adapted to multiples of 64 by the deploy pipeline. The
    disparity comes back at the pair's size, multiplied by W / W_fed."""
    if resolution is not None and scale != 1.0:
        raise ValueError(f"model_predictor: give resolution {resolution} or scale {scale}, not both")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"model_predictor: scale must be a positive number, got {scale!r}")
    device = device or next(model.parameters()).device

    def predict(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        left, right = left.to(device), right.to(device)
        height, width = left.shape[-2:]
        fed = resolution
        if fed is None and scale != 1.0:
            fed = (max(1, round(scale * height)), max(1, round(scale * width)))
        if fed is None:
            return predict_tensor(model, left, right, zoom=zoom).cpu()
        out = predict_tensor(model, resample(left, fed), resample(right, fed), zoom=zoom)
        return (resample(out, (height, width)) * (width / fed[1])).cpu()

    return predict


def evaluate(predict: Callable, dataset, ground_truth=None, batch_size: int = 4,
             progress: bool = False, on_prediction: Optional[Callable] = None) -> Dict[str, float]:
    """Mean PSNR/SSIM (synthesised left image) and pooled EPE/3px/D1 (if ground truth).

    ``ground_truth``: indexable of H x W disparities (NaN invalid), aligned with ``dataset``;
    when None, the samples' own ``disp`` is used where present.
    """
    psnrs, ssims = [], []
    pooled = {"epe": 0.0, "3px": 0.0, "d1": 0.0}
    valid_pixels = 0
    starts = range(0, len(dataset), batch_size)
    if progress and tqdm is not None:
        starts = tqdm(starts, desc="evaluate", unit="batch")
    for start in starts:
        indices = list(range(start, min(len(dataset), start + batch_size)))
        samples = [dataset[i] for i in indices]
        if len({s["left"].shape for s in samples}) > 1:  # pairs of different sizes: one at a time
            groups = [[k] for k in range(len(samples))]
        else:
            groups = [list(range(len(samples)))]
        for group in groups:
            batch = collate_stereo([samples[k] for k in group])
            pred = predict(batch["left"], batch["right"])
            photo = photometric_metrics(batch["left"], batch["right"], pred)
            psnrs.append(photo["psnr"] * len(group))
            ssims.append(photo["ssim"] * len(group))
            for row, k in enumerate(group):
                i = indices[k]
                gt = ground_truth[i] if ground_truth is not None else samples[k]["disp"]
                if on_prediction is not None:
                    on_prediction(i, samples[k], pred[row, 0].numpy())
                if gt is None:
                    continue
                # pooled over the valid pixels of all pairs: per-pair means weighted by counts
                gt = np.asarray(gt, dtype=np.float32)
                metrics = disparity_metrics(pred[row, 0].numpy(), gt)
                count = int(round(metrics["valid_fraction"] * gt.size))
                if count:
                    valid_pixels += count
                    for key in pooled:
                        pooled[key] += metrics[key] * count
    n = len(dataset)
    result = {"pairs": n, "psnr": sum(psnrs) / n if n else math.nan,
              "ssim": sum(ssims) / n if n else math.nan}
    if valid_pixels:
        result.update({key: value / valid_pixels for key, value in pooled.items()})
    return result
