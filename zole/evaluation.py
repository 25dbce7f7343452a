"""Evaluation of a model on a dataset: the metrics each dataset allows.

``evaluate(predict_fn, dataset, ground_truth=None)`` runs the deploy pipeline on every pair
and reports the photometric criterion of the paper (PSNR and SSIM of the left image
synthesised from the right image and the predicted disparity) and, where ground truth
exists, EPE, 3-px error and KITTI D1 pooled over valid pixels.
"""
from __future__ import annotations

import math
from functools import partial
from typing import Callable, Dict, Optional

import numpy as np
import torch

from zole.data import collate_stereo
from zole.inference import predict_tensor
from zole.metrics import disparity_metrics, photometric_metrics
from zole.zoom import rescaled

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None


def model_predictor(model, zoom: float = 1.0, resolution=None, device=None,
                    scale: float = 1.0) -> Callable:
    """The predictor (``zole.zoom``: B x 3 x H x W 0..255 -> B x 1 x H x W positive, here on the
    CPU) of a torch model on ``device`` (default: the model's), ``zole.zoom.rescaled``:
    ``resolution`` (H, W) feeds the network at that size (the paper tests phones at
    1024 x 1024), ``scale`` at round(scale H) x round(scale W) of each batch's own size
    (1024 / 768 = 4/3 for the paper's pairs), both then adapted to multiples of 64 by the deploy
    pipeline; ``zoom`` is eq. (1) at that size. The disparity comes back at the pair's size,
    multiplied by W / W_fed. The arguments are checked here (``UserError``)."""
    device = device or next(model.parameters()).device
    fed = rescaled(partial(predict_tensor, model), zoom=zoom, resolution=resolution, scale=scale)

    def predict(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return fed(left.to(device), right.to(device)).cpu()

    return predict


def evaluate(predict: Callable, dataset, ground_truth=None, batch_size: int = 4,
             progress: bool = False, on_prediction: Optional[Callable] = None,
             on_pair_error: Optional[Callable] = None) -> Dict[str, float]:
    """Mean PSNR/SSIM (synthesised left image) and pooled EPE/3px/D1 (if ground truth).

    ``ground_truth``: indexable of H x W disparities (NaN invalid), aligned with ``dataset``;
    when None, the samples' own ``disp`` is used where present. ``on_prediction(index,
    sample, disparity)`` sees every prediction; ``on_pair_error(index, epe_sum, valid_count)``
    each pair's share of the pooled EPE (pairs with ground truth only).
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
                if on_pair_error is not None:
                    on_pair_error(i, metrics["epe"] * count if count else 0.0, count)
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
