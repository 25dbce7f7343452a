"""WeightedL1Loss: the L1 loss of DispNetC's train net, with the per-pair weights of Zoom and Learn.

Caffe's ``L1Loss`` with ``normalize_by_num_entries: true`` averages |pred - gt| over the valid
(non-NaN) ground-truth entries. Zoom and Learn (Pang et al., CVPR 2018, Sec. 5.1: "We modify
the L1 loss layer of [DispNet]") weights the L1 term of each training pair: 1.2 for synthetic
pairs, 1.0 for target-domain pairs. Both are one layer here::

    bottom[0] pred    any shape, e.g. B x 1 x H x W (after NegReLU)
    bottom[1] target  same shape as pred; NaN marks invalid pixels
    bottom[2] weight  optional: None (= 1), a per-sample vector of length B, or a per-pixel
                      map broadcastable to pred (B x 1 x H x W, or pred's shape)
    top[0]    loss    scalar

    valid  = {entries where target is not NaN},   N = |valid|  (a count, NOT the sum of weights)
    loss   = (1 / N) * sum_{valid} weight * |pred - target|          (0 when N = 0)

    d loss / d pred = g * weight * sign(pred - target) / N  on valid entries, 0 elsewhere

with ``g`` the incoming gradient (top[0]'s diff: the caller's loss weight, Caffe's
``loss_weight``, is applied by multiplying the returned loss) and sign(0) = 0. Dividing by the
count rather than by the sum of weights keeps a weight of 1.2 a real 1.2x emphasis of the
synthetic pairs; normalising by sum(weight) would cancel a uniform weight.

``pred`` must be finite and ``weight`` free of NaN (ValueError naming the blob otherwise): NaN
marks invalid ground truth only. No gradient flows to ``target`` (ground truth, or pseudo
ground truth computed without gradient; Caffe's loss does not propagate to its label) nor to
``weight``: both are detached, and the Function returns None for them.

Three faces: ``weighted_l1_loss`` (functional), ``WeightedL1LossFunction`` (hand-written
backward) and the module ``WeightedL1Loss``. ``weighted_l1_loss_reference`` is the slow,
obviously-correct definition by boolean indexing in float64 that the tests compare against.
"""
from typing import Optional, Tuple

import torch
from torch import nn

__all__ = ["WeightedL1Loss", "weighted_l1_loss", "weighted_l1_loss_reference", "WeightedL1LossFunction"]


def _checked(pred: torch.Tensor, target: torch.Tensor,
             weight: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
    """Checks the blobs; returns (pred, target, weight) with weight in pred's dtype and shaped to
    broadcast against pred (a per-sample vector becomes B x 1 x ... x 1)."""
    if not isinstance(pred, torch.Tensor) or not isinstance(target, torch.Tensor):
        raise ValueError(f"WeightedL1Loss expects tensors, got {type(pred).__name__} and {type(target).__name__}")
    if pred.shape != target.shape:
        raise ValueError(f"WeightedL1Loss pred and target must have the same shape, got pred "
                         f"{tuple(pred.shape)} and target {tuple(target.shape)}")
    if not torch.is_floating_point(pred) or pred.dtype != target.dtype or pred.device != target.device:
        raise ValueError(f"WeightedL1Loss pred and target must be floating point of the same dtype and device, "
                         f"got {pred.dtype}/{pred.device} and {target.dtype}/{target.device}")
    if pred.dim() == 0:
        raise ValueError("WeightedL1Loss pred must have at least one dimension (the batch), got a scalar")
    # Ground truth never takes a gradient, in the functional form as in the Function.
    target = target.detach()
    if not torch.isfinite(pred).all():
        raise ValueError(f"WeightedL1Loss pred {tuple(pred.shape)} contains NaN or inf (only target may "
                         f"mark invalid pixels with NaN)")
    if weight is None:
        return pred, target, None
    if not isinstance(weight, torch.Tensor):
        raise ValueError(f"WeightedL1Loss weight must be None or a tensor, got {type(weight).__name__}")
    if weight.device != pred.device:
        raise ValueError(f"WeightedL1Loss weight is on {weight.device}, pred on {pred.device}")
    batch = pred.shape[0]
    if weight.dim() == 1:
        if weight.shape[0] != batch:
            raise ValueError(f"WeightedL1Loss per-sample weight must have length B = {batch} for pred "
                             f"{tuple(pred.shape)}, got weight {tuple(weight.shape)}")
        weight = weight.reshape((batch,) + (1,) * (pred.dim() - 1))
    elif weight.dim() != pred.dim() or any(w not in (1, p) for w, p in zip(weight.shape, pred.shape)):
        raise ValueError(f"WeightedL1Loss weight must be a length-B vector or a map broadcastable to pred "
                         f"{tuple(pred.shape)} with the same number of dimensions, got weight "
                         f"{tuple(weight.shape)}")
    weight = weight.detach().to(pred.dtype)
    if torch.isnan(weight).any():
        raise ValueError(f"WeightedL1Loss weight {tuple(weight.shape)} contains NaN")
    return pred, target, weight


def _masked_diff(pred: torch.Tensor, target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """pred - target with invalid (NaN target) entries set to 0, and the valid count N >= 1.

    N is clamped to 1 so that an all-invalid batch gives 0 / 1 = 0 and a zero gradient (every
    masked difference is 0) instead of 0 / 0; it stays a tensor so no device sync is needed.
    """
    invalid = torch.isnan(target)
    # pred is finite (checked), so pred - target is NaN exactly where target is: zero those.
    diff = torch.nan_to_num(pred - target, nan=0.0, posinf=float("inf"), neginf=float("-inf"))
    count = (invalid.numel() - invalid.sum()).clamp(min=1).to(pred.dtype)
    return diff, count


def _loss(diff: torch.Tensor, count: torch.Tensor, weight: Optional[torch.Tensor]) -> torch.Tensor:
    absdiff = diff.abs()
    if weight is not None:
        absdiff = absdiff * weight
    return absdiff.sum() / count


def weighted_l1_loss(pred: torch.Tensor, target: torch.Tensor,
                     weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Functional WeightedL1Loss (plain tensor ops: autograd differentiates it, for export and
    inference; ``WeightedL1Loss`` uses the hand-written backward when training)."""
    pred, target, weight = _checked(pred, target, weight)
    diff, count = _masked_diff(pred, target)
    return _loss(diff, count, weight)


class WeightedL1LossFunction(torch.autograd.Function):
    """WeightedL1Loss with the backward written out: g * weight * sign(diff) / N."""

    @staticmethod
    def forward(ctx, pred, target, weight):
        pred, target, weight = _checked(pred, target, weight)
        diff, count = _masked_diff(pred, target)
        ctx.save_for_backward(diff, count, weight)
        return _loss(diff, count, weight)

    @staticmethod
    def backward(ctx, grad_out):
        diff, count, weight = ctx.saved_tensors
        # sign(0) = 0 also zeroes the invalid entries, whose masked difference is 0.
        scale = grad_out / count
        grad_pred = torch.sign(diff) * (scale if weight is None else weight * scale)
        # weight may broadcast (B x 1 x H x W); the product then already has pred's shape
        # because sign(diff) does.
        return grad_pred, None, None


def weighted_l1_loss_reference(pred: torch.Tensor, target: torch.Tensor,
                               weight: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Slow, obviously-correct WeightedL1Loss: boolean-index the valid entries in float64, sum the
    weighted absolute differences, divide by their count. Differentiable by autograd."""
    p, t = pred.double(), target.double()
    if weight is None:
        w = torch.ones_like(p)
    elif weight.dim() == 1 and p.dim() > 1:
        w = weight.double().reshape((-1,) + (1,) * (p.dim() - 1)).expand_as(p)
    else:
        w = weight.double().expand_as(p)
    valid = ~torch.isnan(t)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return (p * 0).sum()  # 0, still connected to pred so backward gives a zero gradient
    return (w[valid] * (p[valid] - t[valid]).abs()).sum() / n_valid


class WeightedL1Loss(nn.Module):
    """Caffe ``L1Loss`` with ``normalize_by_num_entries: true`` and Zoom and Learn's per-pair weights.

    No parameters: the per-scale loss weights (0.2 for loss6..loss2, 1.0 for loss1) and the 1.2
    of synthetic pairs are given by the caller, the former by multiplying the returned loss.
    """

    def forward(self, pred: torch.Tensor, target: torch.Tensor,
                weight: Optional[torch.Tensor] = None) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export() or not torch.is_grad_enabled() or not pred.requires_grad:
            return weighted_l1_loss(pred, target, weight)
        return WeightedL1LossFunction.apply(pred, target, weight)
