"""Caffe blobs <-> state_dict by layer name, against a small hand-written expected layout."""
import numpy as np
import pytest
import torch

from zole.caffe.errors import BlobMismatchError
from zole.caffe.mapping import (ITERATION_COUNT, PER_PIXEL_MEAN_HW, caffe_net_from_state_dict,
                                infer_config, state_dict_from_caffe)
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet

RNG = np.random.default_rng(11)
MEAN = np.array([0.41, 0.43, 0.40], dtype=np.float32).reshape(1, 3, 1, 1)
# Caffe estimates img1s_aug's mean over other images than img0s_aug's: a little different.
MEAN_RIGHT = np.array([0.38, 0.44, 0.47], dtype=np.float32).reshape(1, 3, 1, 1)
MEANS = np.concatenate([MEAN, MEAN_RIGHT])
EXPECTED = {
    "conv1.weight": (4, 3, 3, 3), "conv1.bias": (4,),
    "conv_redir.weight": (2, 4, 1, 1), "conv_redir.bias": (2,),
    "deconv1.weight": (2, 1, 4, 4), "deconv1.bias": (1,),
    "mean": (2, 3, 1, 1),
}
TYPES = {"conv1": "Convolution", "conv_redir": "Convolution", "deconv1": "Deconvolution"}


def _blob(shape, legacy=False):
    data = RNG.standard_normal(shape).astype(np.float32)
    return CaffeBlob(data, legacy_shape=legacy)


def _mean_layer(name, mean=MEAN):
    return CaffeLayer(name, "DataAugmentation", [
        CaffeBlob(np.full((1, 1, 1, 1), 5.0, np.float32)),
        CaffeBlob(np.zeros((1, 3, 2, 2), np.float32)), CaffeBlob(mean.copy())])


def _net(**replace) -> CaffeNet:
    layers = {
        "img0s_aug": _mean_layer("img0s_aug"),
        "img1s_aug": _mean_layer("img1s_aug", MEAN_RIGHT),
        "conv1": CaffeLayer("conv1", "Convolution", [_blob((4, 3, 3, 3)), _blob((4,))]),
        "ReLU1": CaffeLayer("ReLU1", "ReLU"),
        "conv_redir": CaffeLayer("conv_redir", "Convolution", [_blob((2, 4, 1, 1)), _blob((2,))]),
        "corr": CaffeLayer("corr", "Correlation1D"),
        "deconv1": CaffeLayer("deconv1", "Deconvolution", [_blob((2, 1, 4, 4)), _blob((1,))]),
    }
    layers.update(replace)
    return CaffeNet(name="tiny", layers=[layer for layer in layers.values() if layer is not None])


def test_blobs_map_by_name():
    net = _net()
    state_dict = state_dict_from_caffe(net, EXPECTED, layer_types=TYPES)
    assert set(state_dict) == set(EXPECTED)
    for key, tensor in state_dict.items():
        assert tensor.dtype == torch.float32 and tuple(tensor.shape) == EXPECTED[key]
    assert np.array_equal(state_dict["conv1.weight"].numpy(), net.layer("conv1").blobs[0].data)
    assert np.array_equal(state_dict["deconv1.bias"].numpy(), net.layer("deconv1").blobs[1].data)
    assert torch.equal(state_dict["mean"], torch.from_numpy(MEANS))  # left, right


def test_double_blobs_become_float32():
    conv1 = CaffeLayer("conv1", "Convolution", [
        CaffeBlob(RNG.standard_normal((4, 3, 3, 3)).astype(np.float32).astype(np.float64)),
        _blob((4,))])
    state_dict = state_dict_from_caffe(_net(conv1=conv1), EXPECTED)
    assert state_dict["conv1.weight"].dtype == torch.float32
    assert np.array_equal(state_dict["conv1.weight"].numpy(), conv1.blobs[0].data)


def test_legacy_4d_shapes_match_padded_shapes():
    conv1 = CaffeLayer("conv1", "Convolution", [_blob((4, 3, 3, 3), legacy=True),
                                                _blob((1, 1, 1, 4), legacy=True)])
    state_dict = state_dict_from_caffe(_net(conv1=conv1), EXPECTED)
    assert state_dict["conv1.bias"].shape == (4,)
    assert np.array_equal(state_dict["conv1.bias"].numpy(), conv1.blobs[1].data.reshape(4))


def test_a_modern_1x1x1xN_shape_is_not_a_bias_of_N():
    conv1 = CaffeLayer("conv1", "Convolution", [_blob((4, 3, 3, 3)), _blob((1, 1, 1, 4))])
    with pytest.raises(BlobMismatchError, match=r"conv1 blob 1 \(bias\): 1x1x1x4 in the file, 4"):
        state_dict_from_caffe(_net(conv1=conv1), EXPECTED)


def test_every_problem_is_reported_in_one_message():
    net = _net(
        conv1=CaffeLayer("conv1", "Convolution", [_blob((4, 6, 3, 3)), _blob((4,))]),
        conv_redir=None,
        deconv1=CaffeLayer("deconv1", "Deconvolution", [_blob((2, 1, 4, 4))]),
        conv9=CaffeLayer("conv9", "Convolution", [_blob((3, 3, 1, 1)), _blob((3,))]),
    )
    net.layer("ReLU1").blobs.append(_blob((2,)))
    with pytest.raises(BlobMismatchError) as info:
        state_dict_from_caffe(net, EXPECTED, source="net.caffemodel", target="TinyNet")
    message = str(info.value)
    assert message.startswith("net.caffemodel does not match TinyNet")
    for part in ("conv_redir (weight 2x4x1x1, bias 2)",
                 "deconv1 blob 1 (bias) 1",
                 "conv9 (Convolution with 2 blobs)",
                 "ReLU1 (ReLU with 1 blobs)",
                 "conv1 blob 0 (weight): 4x6x3x3 in the file, 4x3x3x3 in the model",
                 "2 missing", "2 extra", "1 mis-shaped"):
        assert part in message, part


def test_an_extra_blob_on_a_known_layer_is_refused():
    net = _net()
    net.layer("conv1").blobs.append(_blob((4,)))
    with pytest.raises(BlobMismatchError, match="1 extra: conv1 blob 2 4"):
        state_dict_from_caffe(net, EXPECTED)


def test_a_layer_of_the_wrong_type_is_refused():
    deconv1 = CaffeLayer("deconv1", "Convolution", [_blob((2, 1, 4, 4)), _blob((1,))])
    with pytest.raises(BlobMismatchError, match="deconv1: type Convolution in the file, "
                                                "Deconvolution in the model"):
        state_dict_from_caffe(_net(deconv1=deconv1), EXPECTED, layer_types=TYPES)
    # HDF5 keeps no types: "" is not checked.
    deconv1.type = ""
    state_dict_from_caffe(_net(deconv1=deconv1), EXPECTED, layer_types=TYPES)


def test_missing_mean_layer_is_refused():
    with pytest.raises(BlobMismatchError, match="missing: img0s_aug"):
        state_dict_from_caffe(_net(img0s_aug=None), EXPECTED)


def test_mean_layer_without_blob_2_is_refused():
    layer = _mean_layer("img0s_aug")
    del layer.blobs[2]
    with pytest.raises(BlobMismatchError, match=r"img0s_aug blob 2 \(per-channel mean\) 1x3x1x1"):
        state_dict_from_caffe(_net(img0s_aug=layer), EXPECTED)


def test_each_image_keeps_its_own_mean():
    far = MEAN + np.float32(0.2)  # refused before there were two means (0.01 apart at most)
    state_dict = state_dict_from_caffe(_net(img1s_aug=_mean_layer("img1s_aug", far)), EXPECTED)
    assert np.array_equal(state_dict["mean"].numpy(), np.concatenate([MEAN, far]))
    # A net with img0s_aug only: its mean is both images'.
    state_dict = state_dict_from_caffe(_net(img1s_aug=None), EXPECTED)
    assert np.array_equal(state_dict["mean"].numpy(), np.concatenate([MEAN, MEAN]))


def test_right_mean_alone_is_refused():
    with pytest.raises(BlobMismatchError, match="missing: img0s_aug .*mean of the left image"):
        state_dict_from_caffe(_net(img0s_aug=None), EXPECTED)


def test_a_net_without_data_augmentation_needs_a_given_mean():
    legacy = _net(img0s_aug=None, img1s_aug=None)
    with pytest.raises(BlobMismatchError) as info:
        state_dict_from_caffe(legacy, EXPECTED, source="old.caffemodel")
    assert str(info.value).startswith("old.caffemodel has no DataAugmentation mean (a legacy V1 "
                                      "net?); pass --mean B G R")
    state_dict = state_dict_from_caffe(legacy, EXPECTED, mean=(0.25, 0.5, 0.75))
    assert state_dict["mean"].shape == (2, 3, 1, 1)
    assert state_dict["mean"].reshape(2, 3).tolist() == [[0.25, 0.5, 0.75]] * 2
    # With other problems too, the hint joins the one message that names them all.
    legacy.layer("conv1").blobs.pop()
    with pytest.raises(BlobMismatchError, match=r"conv1 blob 1 \(bias\) 4.*img0s_aug \(old."
                                                r"caffemodel has no DataAugmentation mean"):
        state_dict_from_caffe(legacy, EXPECTED, source="old.caffemodel")


@pytest.mark.parametrize("mean, message", [
    ((104.0, 117.0, 123.0), "outside 0..1; .*divide 0..255 values by 255"),
    ((0.1, 0.2), "3 finite numbers"),
    ((0.1, float("nan"), 0.3), "3 finite numbers"),
    (("a", "b", "c"), "3 numbers B G R"),
])
def test_a_given_mean_must_be_three_values_in_0_to_1(mean, message):
    with pytest.raises(BlobMismatchError, match=message):
        state_dict_from_caffe(_net(img0s_aug=None, img1s_aug=None), EXPECTED, mean=mean)


def test_a_given_mean_is_refused_when_the_net_has_its_own():
    with pytest.raises(BlobMismatchError, match=r"has its own DataAugmentation mean \(img0s_aug, "
                                                r"img1s_aug blob 2\); drop --mean"):
        state_dict_from_caffe(_net(), EXPECTED, mean=(0.4, 0.4, 0.4))


def test_mean_of_the_wrong_shape_is_refused():
    with pytest.raises(BlobMismatchError, match=r"img0s_aug blob 2 \(per-channel mean\): 3 in"):
        state_dict_from_caffe(_net(img0s_aug=_mean_layer("img0s_aug", MEAN.reshape(3))),
                              EXPECTED)


def test_two_weighted_layers_of_one_name_are_refused():
    net = _net()
    net.layers.append(CaffeLayer("conv1", "Convolution", [_blob((4, 3, 3, 3)), _blob((4,))]))
    with pytest.raises(BlobMismatchError, match="two layers of this name"):
        state_dict_from_caffe(net, EXPECTED)


def test_state_dict_keys_outside_the_contract_are_a_programming_error():
    with pytest.raises(ValueError, match="running_mean"):
        state_dict_from_caffe(_net(), {**EXPECTED, "bn.running_mean": (4,)})


def test_caffe_net_from_state_dict_has_the_deploy_layout():
    state_dict = state_dict_from_caffe(_net(), EXPECTED)
    order = [("conv1", "Convolution"), ("conv_redir", "Convolution"),
             ("deconv1", "Deconvolution")]
    net = caffe_net_from_state_dict(state_dict, order, name="TinyNet")
    assert [(layer.name, layer.type) for layer in net.layers] == \
        [("img0s_aug", "DataAugmentation"), ("img1s_aug", "DataAugmentation")] + order
    for name, mean in (("img0s_aug", MEAN), ("img1s_aug", MEAN_RIGHT)):
        counter, per_pixel, per_channel = net.layer(name).blobs
        assert counter.shape == (1, 1, 1, 1) and counter.data.item() == ITERATION_COUNT
        assert per_pixel.shape == (1, 3) + PER_PIXEL_MEAN_HW
        assert np.array_equal(per_pixel.data, np.broadcast_to(mean, per_pixel.shape))
        assert np.array_equal(per_channel.data, mean)
    assert np.array_equal(net.layer("deconv1").blobs[0].data, state_dict["deconv1.weight"].numpy())
    # And back: the written layout maps to the same state_dict.
    again = state_dict_from_caffe(net, EXPECTED, layer_types=TYPES)
    assert all(torch.equal(again[key], state_dict[key]) for key in EXPECTED)


def test_caffe_net_from_state_dict_refuses_other_keys():
    state_dict = state_dict_from_caffe(_net(), EXPECTED)
    layers = [("conv1", "Convolution"), ("conv_redir", "Convolution"), ("conv9", "Convolution")]
    with pytest.raises(BlobMismatchError, match=r"missing \['conv9.bias', 'conv9.weight'\], "
                                                r"extra \['deconv1.bias', 'deconv1.weight'\]"):
        caffe_net_from_state_dict(state_dict, layers)


def test_caffe_net_from_state_dict_writes_one_mean_to_both_layers():
    state_dict = {**state_dict_from_caffe(_net(), EXPECTED), "mean": torch.from_numpy(MEAN)}
    net = caffe_net_from_state_dict(state_dict, [("conv1", "Convolution"),
                                                 ("conv_redir", "Convolution"),
                                                 ("deconv1", "Deconvolution")])
    for name in ("img0s_aug", "img1s_aug"):
        assert np.array_equal(net.layer(name).blobs[2].data, MEAN)
    state_dict["mean"] = torch.zeros(4, 3, 1, 1)
    with pytest.raises(BlobMismatchError, match="mean has shape 4x3x1x1"):
        caffe_net_from_state_dict(state_dict, [("conv1", "Convolution"),
                                               ("conv_redir", "Convolution"),
                                               ("deconv1", "Deconvolution")])


@pytest.mark.parametrize("conv1_shape, has_redir, config", [
    ((64, 3, 7, 7), True, {"arch": "DispNetC", "width": 1.0}),
    ((8, 3, 7, 7), True, {"arch": "DispNetC", "width": 0.125}),
    ((32, 6, 7, 7), False, {"arch": "DispNetS", "width": 0.5}),
])
def test_infer_config(conv1_shape, has_redir, config):
    conv1 = CaffeLayer("conv1", "Convolution", [_blob(conv1_shape), _blob(conv1_shape[:1])])
    net = _net(conv1=conv1, conv_redir=_net().layer("conv_redir") if has_redir else None)
    assert infer_config(net) == config


@pytest.mark.parametrize("replace, message", [
    ({"conv1": None}, "no conv1 layer"),
    ({"conv_redir": None}, "no conv_redir layer"),
    ({"conv1": CaffeLayer("conv1", "Convolution", [_blob((64, 4, 7, 7))])}, "takes 4 input"),
])
def test_infer_config_refuses_unknown_nets(replace, message):
    with pytest.raises(BlobMismatchError, match=message):
        infer_config(_net(**replace), source="x.caffemodel")
