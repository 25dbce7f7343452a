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


def model_predictor(model, zoom: float = 1.0, resolution=None, device=None) -> Callable:
    """A batch predictor (B x 3 x H x W 0..255 -> B x 1 x H x W positive) for a torch model;
    ``resolution`` (H, W) feeds the network at that size (the paper tests phones at 1024 x 1024)."""
    device = device or next(model.parameters()).device

    def predict(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        left, right = left.to(device), right.to(device)
        if resolution is None:
            return predict_tensor(model, left, right, zoom=zoom).cpu()
        height, width = left.shape[-2:]
        fed = predict_tensor(model, resample(left, resolution), resample(right, resolution), zoom=zoom)
        return (resample(fed, (height, width)) * (width / resolution[1])).cpu()

    return predict


def evaluate(predict: Callable, dataset, ground_truth=None, batch_size: int = 4,
             progress: bool = False, on_prediction: Optional[Callable] = None) -> Dict[str, float]:
    """Mean PSNR/SSIM (synthesised left image) and pooled EPE/3px/D1 (if ground truth).

    ``ground_truth``: indexable of H x W disparities (NaN invalid), aligned with ``dataset``;
    when None, the samples' own ``disp`` is used where present.
    """
    preds, gts, psnrs, ssims = [], [], [], []
    starts = range(0, len(dataset), batch_size)
    if progress and tqdm is not None:
        starts = tqdm(starts, desc="evaluate", unit="batch")
    for start in starts:
        indices = list(range(start, min(len(dataset), start + batch_size)))
        samples = [dataset[i] for i in indices]
        batch = collate_stereo(samples)
        pred = predict(batch["left"], batch["right"])
        photo = photometric_metrics(batch["left"], batch["right"], pred)
        psnrs.append(photo["psnr"] * len(indices))
        ssims.append(photo["ssim"] * len(indices))
        for k, i in enumerate(indices):
            gt = ground_truth[i] if ground_truth is not None else samples[k]["disp"]
            if on_prediction is not None:
                on_prediction(i, samples[k], pred[k, 0].numpy())
            if gt is not None:
                preds.append(pred[k, 0].numpy())
                gts.append(np.asarray(gt, dtype=np.float32))
    n = len(dataset)
    result = {"pairs": n, "psnr": sum(psnrs) / n if n else math.nan,
              "ssim": sum(ssims) / n if n else math.nan}
    if gts:
        metrics = disparity_metrics(np.stack(preds), np.stack(gts))
        result.update({"epe": metrics["epe"], "3px": metrics["3px"], "d1": metrics["d1"]})
    return result
