"""zole.inference: the deploy pipeline, zoom (paper eq. 1), input handling and errors."""
import math
import re

import numpy as np
import pytest
import torch
from torch import nn

from zole.cli import UserError
from zole.inference import adapted_size, predict, predict_tensor, resample
from zole.io import MIN_INPUT_SIZE
from zole.models import DispNetC, DispNetS
from zole.models.dispnet import INPUT_MULTIPLE, preprocess


def caffe_resample_reference(image: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Caffe's Resample LINEAR (antialias: true) kernel, loop by loop: C x H x W -> C x out."""
    channels, in_h, in_w = image.shape
    fx, fy = in_w / out_w, in_h / out_h
    antialias = fx > 1 or fy > 1
    ax, ay = (1 / fx, 1 / fy) if antialias else (1.0, 1.0)
    rx = 2 if fx < 1 else math.ceil(2 / ax)
    ry = 2 if fy < 1 else math.ceil(2 / ay)

    def triangle(x):
        return x + 1 if -1 <= x < 0 else (1 - x if 0 <= x <= 1 else 0.0)

    out = np.zeros((channels, out_h, out_w))
    for yo in range(out_h):
        for xo in range(out_w):
            x_in, y_in = xo * fx + fy / 2 - 0.5, yo * fy + fx / 2 - 0.5
            total, weights = np.zeros(channels), 0.0
            for y in range(round(y_in) - ry, round(y_in) + ry + 1):
                for x in range(round(x_in) - rx, round(x_in) + rx + 1):
                    if 0 <= x < in_w and 0 <= y < in_h:
                        weight = ax * triangle(ax * (x_in - x)) * ay * triangle(ay * (y_in - y))
                        total += weight * image[:, y, x]
                        weights += weight
            out[:, yo, xo] = total / weights
    return out


@pytest.mark.parametrize("sizes", [((6, 8), (12, 16)), ((5, 7), (10, 14)), ((6, 8), (9, 12)),
                                   ((12, 18), (8, 12)), ((9, 9), (6, 6))],
                         ids=["up2", "up2-odd", "up1.5", "down1.5", "down1.5-square"])
def test_resample_is_caffes_resample_layer(sizes):
    (in_h, in_w), (out_h, out_w) = sizes
    image = np.random.default_rng(0).random((2, in_h, in_w))
    ours = resample(torch.from_numpy(image)[None], (out_h, out_w))[0].numpy()
    assert np.allclose(ours, caffe_resample_reference(image, out_h, out_w), atol=1e-12)


def test_adapted_size():
    assert adapted_size(500, 741) == (512, 768)
    assert adapted_size(375, 1242) == (384, 1280)
    assert adapted_size(64, 128) == (64, 128)
    with pytest.raises(ValueError):
        adapted_size(0, 10)


class ConstantNet(nn.Module):
    """Stands in for DispNetC: predict_flow1 = -c everywhere at half the (adapted) input size."""

    def __init__(self, c: float):
        super().__init__()
        self.c = c
        self.register_buffer("mean", torch.full((1, 3, 1, 1), 0.5))
        self.seen = []

    def preprocess(self, bgr, view=None):
        return preprocess(bgr, self.mean)

    def forward(self, img0, img1):
        self.seen.append((tuple(img0.shape), self.training))
        b, _, h, w = img0.shape
        return torch.full((b, 1, h // 2, w // 2), -self.c)


def test_scaling_of_the_deploy_net_with_a_constant_network():
    model = ConstantNet(7.0).train()
    left = np.zeros((500, 741, 3), np.uint8)
    disparity = predict(model, left, left)
    assert model.seen == [((1, 3, 512, 768), False)]
    assert model.training  # mode restored
    assert disparity.shape == (500, 741) and disparity.dtype == np.float32
    assert np.allclose(disparity, 7.0 * 741 / 768, rtol=1e-6)


def test_zoom_scaling_with_a_constant_network():
    """(1/r) down_r(S(up_r(P))): S at 150 x 225 runs the net at 192 x 256."""
    model = ConstantNet(4.0).eval()
    left = torch.zeros(2, 3, 100, 150)
    disparity = predict_tensor(model, left, left, zoom=1.5)
    assert model.seen == [((2, 3, 192, 256), False)]
    assert not model.training
    assert disparity.shape == (2, 1, 100, 150) and disparity.dtype == torch.float32
    assert torch.allclose(disparity, torch.full_like(disparity, 4.0 * 225 / 256 / 1.5), rtol=1e-6)


@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    model = DispNetC(0.125)
    with torch.no_grad():
        model.mean.copy_(torch.tensor([0.35, 0.4, 0.42]).reshape(1, 3, 1, 1))
        # Negative predict_flow1 with structure: a positive disparity after the sign flip.
        model.Convolution11.weight.mul_(0.05)
        model.Convolution11.bias.fill_(-3.0)
    return model.eval()


def images(shape, seed):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_predict_at_a_size_not_multiple_of_64(small_model):
    left, right = images((500, 741, 3), 1), images((500, 741, 3), 2)
    disparity = predict(small_model, left, right)
    assert isinstance(disparity, np.ndarray)
    assert disparity.shape == (500, 741) and disparity.dtype == np.float32
    assert (disparity > 0).all() and disparity.std() > 0
    # the raw predict_flow1, resized and scaled by hand
    with torch.no_grad():
        to_tensor = [torch.from_numpy(a).permute(2, 0, 1)[None].float() for a in (left, right)]
        inputs = [resample(small_model.preprocess(t), (512, 768)) for t in to_tensor]
        flow = small_model(*inputs)
        expected = -resample(flow, (500, 741))[0, 0] * (741 / 768)
    assert np.allclose(disparity, expected.numpy(), rtol=1e-5, atol=1e-5)


def test_zoom_one_is_plain_predict_and_zoom_changes_the_result(small_model):
    left, right = images((96, 160, 3), 3), images((96, 160, 3), 4)
    plain = predict(small_model, left, right)
    assert np.array_equal(predict(small_model, left, right, zoom=1.0), plain)
    assert np.array_equal(predict(small_model, left, right, zoom=1), plain)
    zoomed = predict(small_model, left, right, zoom=1.5)
    assert zoomed.shape == plain.shape and not np.allclose(zoomed, plain)


def test_batched_predict_equals_per_image_predict(small_model):
    left, right = images((2, 90, 130, 3), 5), images((2, 90, 130, 3), 6)
    batched = predict(small_model, left, right)
    assert batched.shape == (2, 90, 130)
    for index in range(2):
        single = predict(small_model, left[index], right[index])
        assert np.allclose(batched[index], single, rtol=1e-5, atol=1e-5)


def test_torch_and_numpy_inputs_agree(small_model):
    left, right = images((2, 70, 100, 3), 7), images((2, 70, 100, 3), 8)
    expected = predict(small_model, left, right)
    for dtype in (torch.uint8, torch.float32, torch.float64):
        as_tensor = [torch.from_numpy(a).permute(0, 3, 1, 2).to(dtype) for a in (left, right)]
        out = predict(small_model, *as_tensor)
        assert isinstance(out, torch.Tensor) and out.shape == (2, 70, 100)
        assert out.dtype == torch.float32
        assert np.allclose(out.numpy(), expected, rtol=1e-5, atol=1e-5)
    tensor = predict_tensor(small_model, *[torch.from_numpy(a).permute(0, 3, 1, 2).float()
                                           for a in (left, right)])
    assert tensor.shape == (2, 1, 70, 100)
    assert np.allclose(tensor[:, 0].numpy(), expected, rtol=1e-5, atol=1e-5)


def test_predict_restores_training_mode_and_needs_no_grad():
    model = DispNetS(0.125).train()
    left = torch.rand(1, 3, 64, 64) * 255
    out = predict_tensor(model, left, left)
    assert model.training and not out.requires_grad


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_predict_tensor_on_cuda_matches_cpu(small_model):
    left, right = torch.rand(1, 3, 70, 90) * 255, torch.rand(1, 3, 70, 90) * 255
    cpu = predict_tensor(small_model, left, right, zoom=1.5)
    gpu_model = DispNetC(0.125)
    gpu_model.load_state_dict(small_model.state_dict())
    gpu = predict_tensor(gpu_model.cuda(), left.cuda(), right.cuda(), zoom=1.5)
    assert gpu.device.type == "cuda"
    assert torch.allclose(gpu.cpu(), cpu, rtol=1e-3, atol=1e-3)


# -- errors ------------------------------------------------------------------------------------
def test_clear_errors(small_model):
    a, b = images((60, 80, 3), 0), images((60, 81, 3), 0)
    with pytest.raises(ValueError, match=r"\(60, 80, 3\) and right \(60, 81, 3\)"):
        predict(small_model, a, b)
    with pytest.raises(ValueError, match="uint8"):
        predict(small_model, a.astype(np.float32), a.astype(np.float32))
    with pytest.raises(ValueError, match="H x W x 3"):
        predict(small_model, images((60, 80, 4), 0), images((60, 80, 4), 0))
    with pytest.raises(ValueError, match="same size"):
        predict(small_model, torch.zeros(1, 3, 60, 80), torch.zeros(1, 3, 60, 64))
    with pytest.raises(ValueError, match="B x 3 x H x W"):
        predict(small_model, torch.zeros(1, 1, 60, 80), torch.zeros(1, 1, 60, 80))
    with pytest.raises(ValueError, match="uint8 or floating"):
        predict(small_model, torch.zeros(1, 3, 60, 80, dtype=torch.int32),
                torch.zeros(1, 3, 60, 80, dtype=torch.int32))
    with pytest.raises(TypeError, match="both be numpy arrays or both torch tensors"):
        predict(small_model, a, torch.zeros(1, 3, 60, 80))
    with pytest.raises(ValueError, match="floating point"):
        predict_tensor(small_model, torch.zeros(1, 3, 60, 80, dtype=torch.uint8),
                       torch.zeros(1, 3, 60, 80, dtype=torch.uint8))
    for zoom in (0, -1.5, math.nan, math.inf, True):
        with pytest.raises(ValueError, match="zoom"):
            predict(small_model, a, a, zoom=zoom)


# -- the smallest input ------------------------------------------------------------------------
def test_the_minimum_size_is_the_networks_downsampling():
    assert MIN_INPUT_SIZE == INPUT_MULTIPLE == 64
    # from 64 px on, the deploy resize enlarges by less than 2x; below, by 64 / H
    assert max(adapted_size(h, h)[0] / h for h in range(MIN_INPUT_SIZE, 1000)) < 2
    assert adapted_size(8, 8)[0] / 8 == 8


@pytest.mark.parametrize("size, zoom, message", [
    ((1, 1), 1.0, "the images are 1x1 (W x H); DispNetC needs at least 64 px per side"),
    ((8, 8), 1.0, "the images are 8x8"),
    ((64, 40), 1.0, "the images are 40x64"),
    ((8, 8), 10.0, "the images are 8x8"),
    ((100, 90), 0.5, "the images zoomed by 0.5 are 45x50"),
])
def test_predict_refuses_images_below_the_minimum(small_model, size, zoom, message):
    image = images((*size, 3), 0)
    with pytest.raises(UserError, match=re.escape(message)):
        predict(small_model, image, image, zoom=zoom)
    tensor = torch.from_numpy(image).permute(2, 0, 1)[None]
    with pytest.raises(UserError, match=re.escape(message)):
        predict(small_model, tensor, tensor, zoom=zoom)
    # predict_tensor is the pipeline itself (training crops, graph tests): any size
    assert predict_tensor(small_model, tensor.float(), tensor.float()).shape == (1, 1, *size)


def test_predict_takes_the_minimum(small_model):
    image = images((MIN_INPUT_SIZE, MIN_INPUT_SIZE, 3), 1)
    assert predict(small_model, image, image).shape == (MIN_INPUT_SIZE, MIN_INPUT_SIZE)
