"""DispNetC / DispNetS: Caffe structure, an independent reference forward, shapes, mean, errors."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from layers import correlation1d_reference
from zole.models import (PREDICTIONS, DispNetC, DispNetS, build_model, compute_channel_mean,
                         preprocess)

SMALL = 0.125

# The Caffe release's DispNetCorr1D deploy.tpl.prototxt (Mayer et al., CVPR 2016), written out by
# hand (not from the model's table): kernel/stride/pad and channels.
ENCODER = {  # name: (kernel, stride, pad, out)
    "conv1": (7, 2, 3, 64), "conv2": (5, 2, 2, 128), "conv_redir": (1, 1, 0, 64),
    "conv3": (5, 2, 2, 256), "conv3_1": (3, 1, 1, 256), "conv4": (3, 2, 1, 512),
    "conv4_1": (3, 1, 1, 512), "conv5": (3, 2, 1, 512), "conv5_1": (3, 1, 1, 512),
    "conv6": (3, 2, 1, 1024), "conv6_1": (3, 1, 1, 1024),
}
DECONV_OUT = {"deconv5": 512, "deconv4": 256, "deconv3": 128, "deconv2": 64, "deconv1": 32}
ICONV_OUT = {"Convolution2": 512, "Convolution4": 256, "Convolution6": 128, "Convolution8": 64,
             "Convolution10": 32}
PREDICT = ("Convolution1", "Convolution3", "Convolution5", "Convolution7", "Convolution9",
           "Convolution11")
UPSAMPLE = ("upsample_flow6to5", "upsample_flow5to4", "upsample_flow4to3", "upsample_flow3to2",
            "upsample_flow2to1")
# Input channels of the concatenations (the release prototxt's decoder Concat layers and
# [corr, conv_redir]).
IN_CHANNELS_C = {"conv1": 3, "conv3": 145, "Convolution2": 1025, "Convolution4": 769,
                 "Convolution6": 385, "Convolution8": 193, "Convolution10": 97}
IN_CHANNELS_S = {"conv1": 6, "conv3": 128, "Convolution2": 1025, "Convolution4": 769,
                 "Convolution6": 385, "Convolution8": 193, "Convolution10": 97}
CAFFE_ORDER_C = ["conv1", "conv2", "conv_redir", "conv3", "conv3_1", "conv4", "conv4_1", "conv5",
                 "conv5_1", "conv6", "conv6_1",
                 "Convolution1", "deconv5", "upsample_flow6to5", "Convolution2", "Convolution3",
                 "deconv4", "upsample_flow5to4", "Convolution4", "Convolution5",
                 "deconv3", "upsample_flow4to3", "Convolution6", "Convolution7",
                 "deconv2", "upsample_flow3to2", "Convolution8", "Convolution9",
                 "deconv1", "upsample_flow2to1", "Convolution10", "Convolution11"]


@pytest.fixture(scope="module")
def full_models():
    """Width 1.0 skeletons on the meta device: structure only, no 42 M-parameter init."""
    with torch.device("meta"):
        return {"DispNetC": DispNetC(1.0), "DispNetS": DispNetS(1.0)}


def random_small(cls, seed=0, width=SMALL):
    torch.manual_seed(seed)
    model = cls(width)
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if name.endswith(".bias") and parameter.requires_grad:
                parameter.normal_(0.0, 0.1)
        model.mean.copy_(torch.tensor([0.40, 0.43, 0.45]).reshape(1, 3, 1, 1))
    return model


# -- structure at width 1.0 -------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["DispNetC", "DispNetS"])
def test_caffe_layers_names_types_order(full_models, arch):
    model = full_models[arch]
    expected = [n for n in CAFFE_ORDER_C if arch == "DispNetC" or n != "conv_redir"]
    layers = model.caffe_layers()
    assert [name for name, _, _ in layers] == expected
    for name, caffe_type, module in layers:
        assert module is getattr(model, name)  # a direct child under its Caffe name
        if name in DECONV_OUT or name in UPSAMPLE:
            assert caffe_type == "Deconvolution" and type(module) is nn.ConvTranspose2d
        else:
            assert caffe_type == "Convolution" and type(module) is nn.Conv2d
    keys = {f"{name}.{p}" for name in expected for p in ("weight", "bias")} | {"mean"}
    assert set(model.state_dict()) == keys
    assert model.arch == arch and model.width == 1.0
    assert hasattr(model, "corr") == (arch == "DispNetC")


@pytest.mark.parametrize("arch", ["DispNetC", "DispNetS"])
def test_kernels_strides_pads_channels_match_reference(full_models, arch):
    model = full_models[arch]
    in_channels = IN_CHANNELS_C if arch == "DispNetC" else IN_CHANNELS_S
    for name, (k, s, p, out) in ENCODER.items():
        if name == "conv_redir" and arch == "DispNetS":
            continue
        module = getattr(model, name)
        assert (module.kernel_size, module.stride, module.padding) == ((k, k), (s, s), (p, p)), name
        assert module.out_channels == out, name
    for name, out in {**DECONV_OUT, **{n: 1 for n in UPSAMPLE}}.items():
        module = getattr(model, name)
        assert (module.kernel_size, module.stride, module.padding) == ((4, 4), (2, 2), (1, 1))
        assert module.out_channels == out
        # Caffe deconvolution blob layout: in x out x kH x kW
        assert tuple(module.weight.shape) == (module.in_channels, out, 4, 4)
    for name, out in {**ICONV_OUT, **{n: 1 for n in PREDICT}}.items():
        module = getattr(model, name)
        assert (module.kernel_size, module.stride, module.padding) == ((3, 3), (1, 1), (1, 1))
        assert module.out_channels == out
    for name, channels in in_channels.items():
        assert getattr(model, name).in_channels == channels, name
        assert getattr(model, name).weight.shape[1] == channels, name  # conv: out x in x kH x kW
    assert model.Convolution1.in_channels == 1024 and model.deconv5.in_channels == 1024
    assert model.deconv4.in_channels == 512 and model.upsample_flow6to5.in_channels == 1


def test_correlation_parameters_of_dispnetc(full_models):
    corr = full_models["DispNetC"].corr
    assert (corr.pad, corr.kernel_size, corr.max_displacement, corr.stride_1, corr.stride_2) == (
        40, 1, 40, 1, 1)
    assert corr.out_channels == 81


def test_width_scales_channels_except_correlation_and_predictions():
    model = DispNetC(0.25)
    assert model.conv1.out_channels == 16 and model.conv6_1.out_channels == 256
    assert model.deconv1.out_channels == 8 and model.Convolution10.out_channels == 8
    assert model.conv3.in_channels == 81 + 16  # 81 correlation channels never scale
    assert all(getattr(model, name).out_channels == 1 for name in PREDICT + UPSAMPLE)
    tiny = DispNetS(0.001)
    assert all(module.out_channels >= 1 for _, _, module in tiny.caffe_layers())
    assert tiny.conv1.in_channels == 6


@pytest.mark.parametrize("width", [0, -1.0, math.nan, math.inf, "1", True])
def test_bad_width_is_refused(width):
    with pytest.raises(ValueError, match="width"):
        DispNetC(width)


def test_build_model():
    assert isinstance(build_model("DispNetC", width=SMALL), DispNetC)
    model = build_model("DispNetS", width=0.125)
    assert (type(model), model.width, model.arch) == (DispNetS, 0.125, "DispNetS")
    with pytest.raises(ValueError, match="unknown architecture 'FlowNetC'"):
        build_model("FlowNetC")


def test_initialisation_is_caffe_msra_and_constant_bias():
    torch.manual_seed(0)
    model = DispNetC(0.5)
    for name, caffe_type, module in model.caffe_layers():
        weight = module.weight.detach()
        fan_in = weight[0].numel()  # Caffe: count / shape[0], for conv and deconvolution blobs
        assert torch.count_nonzero(module.bias) == 0, name
        if weight.numel() >= 20000:
            std = weight.std().item()
            assert abs(std / math.sqrt(2.0 / fan_in) - 1) < 0.05, (name, std)
            assert abs(weight.mean().item()) < 0.05 * std, name
        frozen = caffe_type == "Deconvolution"
        assert module.bias.requires_grad is not frozen, name
        assert module.weight.requires_grad, name


# -- an independent forward -------------------------------------------------------------------
def _conv(model, name, x, stride, pad, relu):
    module = getattr(model, name)
    y = F.conv2d(x, module.weight, module.bias, stride=stride, padding=pad)
    return F.leaky_relu(y, 0.1) if relu else y


def _deconv(model, name, x, relu):
    module = getattr(model, name)
    y = F.conv_transpose2d(x, module.weight, module.bias, stride=2, padding=1)
    return F.leaky_relu(y, 0.1) if relu else y


def reference_forward(model, img0, img1):
    """DispNetC / DispNetS written straight from the release's deploy prototxt, slow correlation."""
    if model.arch == "DispNetC":
        conv1a = _conv(model, "conv1", img0, 2, 3, True)
        conv1b = _conv(model, "conv1", img1, 2, 3, True)
        conv2a = _conv(model, "conv2", conv1a, 2, 2, True)
        conv2b = _conv(model, "conv2", conv1b, 2, 2, True)
        corr = correlation1d_reference(conv2a, conv2b, 40, 1, 40, 1, 1)
        redir = _conv(model, "conv_redir", conv2a, 1, 0, True)
        x = torch.cat([corr, redir], 1)
        skip1, skip2 = conv1a, conv2a
    else:
        skip1 = _conv(model, "conv1", torch.cat([img0, img1], 1), 2, 3, True)
        skip2 = x = _conv(model, "conv2", skip1, 2, 2, True)
    conv3 = _conv(model, "conv3", x, 2, 2, True)
    conv3_1 = _conv(model, "conv3_1", conv3, 1, 1, True)
    conv4_1 = _conv(model, "conv4_1", _conv(model, "conv4", conv3_1, 2, 1, True), 1, 1, True)
    conv5_1 = _conv(model, "conv5_1", _conv(model, "conv5", conv4_1, 2, 1, True), 1, 1, True)
    conv6_1 = _conv(model, "conv6_1", _conv(model, "conv6", conv5_1, 2, 1, True), 1, 1, True)
    predictions = [_conv(model, "Convolution1", conv6_1, 1, 1, False)]
    feature = conv6_1
    levels = [("deconv5", "upsample_flow6to5", conv5_1, "Convolution2", "Convolution3"),
              ("deconv4", "upsample_flow5to4", conv4_1, "Convolution4", "Convolution5"),
              ("deconv3", "upsample_flow4to3", conv3_1, "Convolution6", "Convolution7"),
              ("deconv2", "upsample_flow3to2", skip2, "Convolution8", "Convolution9"),
              ("deconv1", "upsample_flow2to1", skip1, "Convolution10", "Convolution11")]
    for deconv, upsample, skip, iconv, predict in levels:
        up = _deconv(model, deconv, feature, True)
        flow_up = _deconv(model, upsample, predictions[-1], False)
        feature = _conv(model, iconv, torch.cat([skip, up, flow_up], 1), 1, 1, False)
        predictions.append(_conv(model, predict, feature, 1, 1, False))
    return predictions


@pytest.mark.parametrize("cls", [DispNetC, DispNetS])
@pytest.mark.parametrize("size", [(64, 128), (128, 192)])
def test_forward_matches_reference_in_train_and_eval(cls, size):
    model = random_small(cls, seed=1)
    torch.manual_seed(2)
    img0 = torch.randn(2, 3, *size)
    img1 = torch.randn(2, 3, *size)
    with torch.no_grad():
        reference = reference_forward(model, img0, img1)
        model.train()
        outputs = model(img0, img1)
        model.eval()
        final = model(img0, img1)
    assert isinstance(outputs, tuple) and len(outputs) == 6
    h, w = size
    for level, (output, expected) in enumerate(zip(outputs, reference)):
        scale = 2 ** (6 - level)
        assert output.shape == (2, 1, h // scale, w // scale)
        assert torch.allclose(output, expected, rtol=1e-4, atol=1e-4 * expected.abs().max())
    assert final.shape == (2, 1, h // 2, w // 2)
    assert torch.allclose(final, outputs[-1], rtol=1e-5, atol=1e-6)
    # Raw predictions: no NegReLU or other activation, both signs occur.
    assert (final < 0).any() and (final > 0).any()


def test_training_mode_backpropagates_to_trainable_parameters_only():
    model = random_small(DispNetC, seed=3).train()
    img = torch.randn(1, 3, 64, 128)
    loss = sum(prediction.abs().mean() for prediction in model(img, img.flip(-1)))
    loss.backward()
    for name, caffe_type, module in model.caffe_layers():
        assert module.weight.grad is not None and torch.isfinite(module.weight.grad).all(), name
        assert (module.bias.grad is None) == (caffe_type == "Deconvolution"), name


@pytest.mark.parametrize("cls, expected", [(DispNetC, 18), (DispNetS, 15)])
def test_leaky_relu_exactly_where_caffe_has_it(cls, expected):
    """Raw module outputs (hooks) against the blobs: a top is leaky-ReLU'd or left as is."""
    model = random_small(cls, seed=4, width=0.25).eval()
    raw = {}

    def hook(module, inputs, output):
        raw[module] = output.detach().clone()

    for _, _, module in model.caffe_layers():
        module.register_forward_hook(hook)
    torch.manual_seed(5)
    with torch.no_grad():
        blobs = model.forward_blobs(torch.randn(1, 3, 128, 256), torch.randn(1, 3, 128, 256))
    activated = []
    for spec in (e for e in model.LAYER_TABLE if e.type != "Correlation1D"):
        outputs = raw[getattr(model, spec.name)].chunk(len(spec.tops), 0)
        for top, output in zip(spec.tops, outputs):
            assert (output < 0).any(), top
            if torch.equal(blobs[top], F.leaky_relu(output, 0.1)):
                activated.append(top)
            else:
                assert torch.equal(blobs[top], output), top
    assert len(activated) == expected
    encoder = [t for t in activated if t.startswith("conv")]
    assert sorted(set(activated) - set(encoder)) == sorted(DECONV_OUT)
    if cls is DispNetC:
        assert sorted(encoder) == sorted(["conv1a", "conv1b", "conv2a", "conv2b", "conv_redir",
                                          "conv3", "conv3_1", "conv4", "conv4_1", "conv5",
                                          "conv5_1", "conv6", "conv6_1"])


def test_shared_weights_for_both_views():
    model = random_small(DispNetC, seed=6).eval()
    img0, img1 = torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        blobs = model.forward_blobs(img0, img1)
        alone = F.leaky_relu(model.conv1(img1), 0.1)
    assert torch.allclose(blobs["conv1b"], alone, atol=1e-5)
    assert not torch.allclose(blobs["conv1a"], blobs["conv1b"])


# -- mean and preprocessing -------------------------------------------------------------------
def test_mean_buffer_and_preprocess():
    model = DispNetC(SMALL)
    assert model.mean.shape == (2, 3, 1, 1) and model.mean.dtype == torch.float32
    assert "mean" in model.state_dict() and "mean" not in dict(model.named_parameters())
    model.mean.copy_(torch.tensor([0.1, 0.2, 0.3]).reshape(1, 3, 1, 1))  # one value: both views
    assert torch.equal(model.mean[0], model.mean[1])
    bgr = torch.full((2, 3, 4, 5), 255.0)
    bgr[:, 1] = 51.0
    for out in (model.preprocess(bgr), model.preprocess(bgr, "left"),
                model.preprocess(bgr, "right")):
        assert torch.allclose(out[:, 0], torch.full((2, 4, 5), 0.9))
        assert torch.allclose(out[:, 1], torch.full((2, 4, 5), 0.0), atol=1e-7)
        assert torch.allclose(out[:, 2], torch.full((2, 4, 5), 0.7))
    # The means travel with the state_dict (what the checkpoint code loads from img0s_aug and
    # img1s_aug).
    other = DispNetC(SMALL)
    other.load_state_dict(model.state_dict())
    assert torch.equal(other.mean, model.mean)
    with pytest.raises(ValueError, match="B x 3 x H x W"):
        preprocess(torch.zeros(3, 4, 5), model.mean[0])
    with pytest.raises(ValueError, match="floating point"):
        model.preprocess(torch.zeros(1, 3, 4, 5, dtype=torch.uint8))
    with pytest.raises(ValueError, match="view must be one of"):
        model.preprocess(bgr, "img0")
    # Both rows at once would broadcast over a batch of two: refused.
    with pytest.raises(ValueError, match=r"one view's mean \(3 values\), got shape \(2, 3, 1, 1\)"):
        preprocess(bgr, model.mean)


def test_each_view_has_its_own_mean():
    model = DispNetC(SMALL)
    model.mean.copy_(torch.tensor([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]).reshape(2, 3, 1, 1))
    bgr = torch.rand(1, 3, 4, 5) * 255
    assert torch.allclose(model.preprocess(bgr, "left"),
                          bgr / 255 - torch.tensor([0.1, 0.2, 0.3]).reshape(1, 3, 1, 1), atol=1e-6)
    assert torch.allclose(model.preprocess(bgr, "right"),
                          bgr / 255 - torch.tensor([0.4, 0.5, 0.6]).reshape(1, 3, 1, 1), atol=1e-6)
    # Which mean is meant cannot be guessed once they differ.
    with pytest.raises(ValueError, match=r"two different means .* preprocess\(image, 'left'\)"):
        model.preprocess(bgr)
    # A state_dict of one mean (before there were two) loads as that mean for both views.
    old = dict(model.state_dict())
    old["mean"] = torch.tensor([0.7, 0.8, 0.9]).reshape(1, 3, 1, 1)
    model.load_state_dict(old)
    assert torch.equal(model.mean, old["mean"].expand(2, 3, 1, 1))
    assert old["mean"].shape == (1, 3, 1, 1)  # the caller's dict is not changed


def test_compute_channel_mean_weights_every_pixel_equally():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (10, 20, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (2, 5, 6, 3), dtype=np.uint8)
    c = torch.rand(1, 3, 7, 7) * 255
    pixels = np.concatenate([a.reshape(-1, 3), b.reshape(-1, 3),
                             c.permute(0, 2, 3, 1).reshape(-1, 3).numpy()]).astype(np.float64)
    mean = compute_channel_mean(iter([a, b, c]))
    assert mean.shape == (1, 3, 1, 1) and mean.dtype == torch.float32
    assert np.allclose(mean.flatten().numpy(), pixels.mean(0) / 255.0, atol=1e-7)
    assert torch.allclose(compute_channel_mean([c[0]]), c.mean((0, 2, 3)).reshape(1, 3, 1, 1) / 255)
    with pytest.raises(ValueError, match="no images"):
        compute_channel_mean([])
    with pytest.raises(ValueError, match="image 1"):
        compute_channel_mean([a, np.zeros((4, 4))])
    with pytest.raises(TypeError, match="image 0"):
        compute_channel_mean([[1, 2, 3]])


# -- errors ------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(1, 3, 100, 128), (1, 3, 64, 96), (1, 3, 0, 64)])
def test_raw_module_refuses_sizes_not_multiple_of_64(shape):
    model = DispNetC(SMALL).eval()
    with pytest.raises(ValueError, match="multiple of 64") as info:
        model(torch.zeros(shape), torch.zeros(shape))
    assert f"{shape[2]} x {shape[3]}" in str(info.value)


def test_raw_module_refuses_mismatched_or_wrong_channel_inputs():
    model = DispNetS(SMALL).eval()
    with pytest.raises(ValueError, match=r"img0 \(1, 3, 64, 64\) and img1 \(1, 3, 64, 128\)"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 128))
    with pytest.raises(ValueError, match="img1 must be B x 3 x H x W"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 4, 64, 64))
    with pytest.raises(TypeError):
        model(np.zeros((1, 3, 64, 64)), torch.zeros(1, 3, 64, 64))


def test_predictions_are_named_coarse_to_fine():
    assert PREDICTIONS == tuple(f"predict_flow{level}" for level in range(6, 0, -1))


def test_nhwc_speed_path_equals_nchw():
    model = random_small(DispNetC, seed=7).eval()
    img0, img1 = torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        fast = model(img0, img1)
        model.channels_last_on_cpu = False
        plain = model(img0, img1)
    assert torch.allclose(fast, plain, rtol=1e-4, atol=1e-5 * plain.abs().max())
