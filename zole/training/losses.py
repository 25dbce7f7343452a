"""Losses of the Caffe train nets, built from the Caffe-style layers.

DispNetC predicts NEGATIVE disparity in full-resolution pixels. The supervised net
(``prototxt_ref/DispNetC_train.prototxt``) compares each of predict_flow6 .. predict_flow1,
clamped by NegReLU, with the negated ground truth brought to its size by Downsample (values
not rescaled), by the L1 loss normalised by the number of valid entries, weighted
0.2 .. 0.2, 1.0.

ZOLE fine-tunes on the full-resolution output only: predict_flow1 (half the input size) is
clamped by NegReLU, resized bilinearly to the input size as the deploy net resizes it, and
negated: ``full_resolution``. No multi-scale term remains there: the paper defines both its
L1 terms and the graph term on the full-resolution map S(P; Theta).
"""
from __future__ import annotations

from typing import Sequence

import torch

from layers import downsample, neg_relu, weighted_l1_loss
from zole.config import DISPNET_LOSS_WEIGHTS
from zole.inference import resample


def multiscale_l1_loss(predictions: Sequence[torch.Tensor], disparity: torch.Tensor,
                       loss_weights: Sequence[float] = DISPNET_LOSS_WEIGHTS):
    """Sum over scales of weight * L1(NegReLU(predict_flowN), -Downsample(gt)).

    ``predictions``: predict_flow6 .. predict_flow1 (negative); ``disparity``: B x 1 x H x W
    positive ground truth, NaN invalid. Returns (total, per-scale list of floats).
    """
    if len(predictions) != len(loss_weights):
        raise ValueError(f"{len(predictions)} predictions but {len(loss_weights)} loss weights")
    total, terms = 0.0, []
    for prediction, weight in zip(predictions, loss_weights):
        target = -downsample(disparity, prediction.shape[-2], prediction.shape[-1])
        term = weighted_l1_loss(neg_relu(prediction), target)
        terms.append(float(term.detach()))
        total = total + weight * term
    return total, terms


def full_resolution(predict_flow1: torch.Tensor, size) -> torch.Tensor:
    """Positive full-resolution disparity S(P; Theta) from predict_flow1 (B x 1 x H/2 x W/2)."""
    return -resample(neg_relu(predict_flow1), size)
