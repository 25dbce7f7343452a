"""The deploy pipeline of the Caffe release (``prototxt_ref/DispNetC_deploy.prototxt``) and the
zoomed prediction of the paper (eq. 1).

Deploy net, for two BGR images of W x H (``_deploy``)::

    img0s = img0 x 1/255 - mean                     Eltwise coeff 1/255, img0s_aug (blob 2)
    aH, aW = ceil(H / 64) 64, ceil(W / 64) 64       adapted size
    img0_nomean_resize = Resample(img0s, aW x aH)   LINEAR
    predict_flow1 = net(img0_nomean_resize, ...)    aH/2 x aW/2, negative disparity
    disparity = -(W / aW) Resample(predict_flow1, W x H)

Zoom (paper eq. 1), ``r`` = ``zoom``: ``D' = (1 / r) down_r(S(up_r(P)))`` where ``up_r`` resizes
both images to round(r H) x round(r W), ``S`` is the deploy net above at that size and
``down_r`` resizes its disparity back to H x W: ``zole.zoom.rescaled`` of the deploy net, the
operator every predictor (evaluation, scale diversity, the ONNX runtime) is zoomed with.
``r = 1`` is the plain deploy net.

``predict`` (images) refuses pairs smaller than ``zole.io.MIN_INPUT_SIZE`` (64) pixels per side,
before or after the zoom: the deploy resize would only enlarge and blur them (see the
constant). ``predict_tensor`` is the pipeline itself and takes any size (training crops, tests
of the ONNX graph against it).

Resizing (``resample``, defined in ``zole.zoom``) mirrors Caffe's Resample layer (type LINEAR,
antialias: true, as in every Resample of the release): PyTorch's bilinear
``align_corners=False`` when enlarging, its ``antialias=True`` triangle when shrinking.
"""
from __future__ import annotations

from functools import partial
from typing import Tuple, Union

import numpy as np
import torch
from torch import nn

from zole.cli import UserError
from zole.io import check_input_size
from zole.models.dispnet import INPUT_MULTIPLE
from zole.zoom import check_zoom, resample, rescaled, seen_size

__all__ = ["adapted_size", "resample", "predict_tensor", "predict"]

ArrayOrTensor = Union[np.ndarray, torch.Tensor]


def adapted_size(height: int, width: int) -> Tuple[int, int]:
    """(aH, aW) = (ceil(H / 64) 64, ceil(W / 64) 64): the deploy net's input size."""
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height} x {width} (H x W)")
    return (-(-height // INPUT_MULTIPLE) * INPUT_MULTIPLE,
            -(-width // INPUT_MULTIPLE) * INPUT_MULTIPLE)


def _model_device_dtype(model: nn.Module) -> Tuple[torch.device, torch.dtype]:
    for tensor in list(model.parameters()) + list(model.buffers()):
        if tensor.is_floating_point():
            return tensor.device, tensor.dtype
    return torch.device("cpu"), torch.float32


def _deploy(model: nn.Module, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Positive disparity B x 1 x H x W of the deploy net; left/right B x 3 x H x W, 0..255."""
    height, width = left.shape[-2:]
    adapted = adapted_size(height, width)
    img0 = resample(model.preprocess(left, "left"), adapted)
    img1 = resample(model.preprocess(right, "right"), adapted)
    flow = model(img0, img1)
    expected = (left.shape[0], 1, adapted[0] // 2, adapted[1] // 2)
    if not isinstance(flow, torch.Tensor) or tuple(flow.shape) != expected:
        shape = tuple(flow.shape) if isinstance(flow, torch.Tensor) else type(flow).__name__
        raise ValueError(f"the model returned {shape} in eval mode, expected predict_flow1 of "
                         f"shape {expected} for input {tuple(img0.shape)}")
    # Eltwise coeff W / aW (disparity in input pixels), then the sign flip of the PFM writer.
    return resample(flow, (height, width)) * (-(width / adapted[1]))


def _check_seen_size(height: int, width: int, zoom: float) -> None:
    """The pair and, zoomed, what the network sees: at least MIN_INPUT_SIZE per side."""
    check_input_size(height, width)
    if zoom != 1.0:
        check_input_size(*seen_size(height, width, zoom), f"the images zoomed by {zoom:g}")


def _check_pair(left: torch.Tensor, right: torch.Tensor, where: str) -> None:
    for label, image in (("left", left), ("right", right)):
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"{where}: {label} must be B x 3 x H x W (BGR), got "
                             f"{tuple(image.shape)}")
    if left.shape != right.shape:
        raise ValueError(f"{where}: left {tuple(left.shape)} and right {tuple(right.shape)} "
                         "must have the same size")
    if left.shape[0] == 0 or left.shape[2] == 0 or left.shape[3] == 0:
        raise ValueError(f"{where}: empty images {tuple(left.shape)}")


@torch.no_grad()
def predict_tensor(model: nn.Module, left: torch.Tensor, right: torch.Tensor,
                   zoom: float = 1.0) -> torch.Tensor:
    """Positive disparity B x 1 x H x W (float32, on ``left``'s device) of the deploy net.

    ``left``, ``right``: float B x 3 x H x W BGR in 0..255 on any device (moved to the model's).
    ``zoom`` = r != 1 gives the paper's eq. (1), (1/r) down_r(S(up_r(P))), the pseudo ground
    truth of ZOLE. The model runs in eval mode and gets its previous mode back.
    """
    for label, image in (("left", left), ("right", right)):
        if not isinstance(image, torch.Tensor) or not image.is_floating_point():
            kind = image.dtype if isinstance(image, torch.Tensor) else type(image).__name__
            raise ValueError(f"predict_tensor: {label} must be a floating point torch.Tensor "
                             f"(BGR 0..255), got {kind}")
    _check_pair(left, right, "predict_tensor")
    deploy = rescaled(partial(_deploy, model), zoom=zoom)
    device, dtype = _model_device_dtype(model)
    out_device = left.device
    left, right = left.to(device, dtype), right.to(device, dtype)
    was_training = model.training
    model.eval()
    try:
        disparity = deploy(left, right)
    finally:
        model.train(was_training)
    return disparity.to(out_device, torch.float32)


def _numpy_to_tensor(image: np.ndarray, label: str) -> torch.Tensor:
    if image.dtype != np.uint8:
        raise ValueError(f"predict: {label} numpy image must be uint8 BGR (as cv2.imread gives), "
                         f"got {image.dtype}")
    if image.ndim not in (3, 4) or image.shape[-1] != 3:
        raise ValueError(f"predict: {label} numpy image must be H x W x 3 or N x H x W x 3 (BGR), "
                         f"got shape {image.shape}")
    batch = image[None] if image.ndim == 3 else image
    return torch.from_numpy(np.ascontiguousarray(batch)).permute(0, 3, 1, 2).float()


def predict(model: nn.Module, left: ArrayOrTensor, right: ArrayOrTensor,
            zoom: float = 1.0) -> ArrayOrTensor:
    """Positive float32 disparity of the left view, at the input size.

    ``left``, ``right``: BGR images of equal size, either numpy uint8 H x W x 3 (-> H x W) or
    N x H x W x 3 (-> N x H x W), or torch uint8/float N x 3 x H x W in 0..255 (-> torch
    N x H x W on the same device). ``zoom``: see ``predict_tensor``. Both sides of the pair,
    zoomed or not, must have at least ``zole.io.MIN_INPUT_SIZE`` (64) pixels (``UserError``).
    """
    if isinstance(left, np.ndarray) and isinstance(right, np.ndarray):
        if left.shape != right.shape:
            raise UserError(f"predict: left {left.shape} and right {right.shape} must have the "
                             "same size")
        single = left.ndim == 3
        tensors = (_numpy_to_tensor(left, "left"), _numpy_to_tensor(right, "right"))
        _check_seen_size(*tensors[0].shape[-2:], check_zoom(zoom))
        disparity = predict_tensor(model, *tensors, zoom=zoom)[:, 0].cpu().numpy()
        return disparity[0] if single else disparity
    if isinstance(left, torch.Tensor) and isinstance(right, torch.Tensor):
        for label, image in (("left", left), ("right", right)):
            if image.dtype != torch.uint8 and not image.is_floating_point():
                raise ValueError(f"predict: {label} tensor must be uint8 or floating point "
                                 f"(BGR 0..255), got {image.dtype}")
        _check_pair(left, right, "predict")
        _check_seen_size(*left.shape[-2:], check_zoom(zoom))
        return predict_tensor(model, left.float(), right.float(), zoom=zoom)[:, 0]
    raise TypeError(f"predict: left and right must both be numpy arrays or both torch tensors, "
                    f"got {type(left).__name__} and {type(right).__name__}")
