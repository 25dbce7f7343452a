"""Caffe checkpoints of the real DispNetC, written here in wire format, through the converter.

caffemodel (every encoding Caffe has used) -> .pt -> .caffemodel.h5 must be bit-exact, and the
converted model must compute exactly what the model the weights came from computes.
"""
import hashlib

import h5py
import numpy as np
import pytest
import torch

from zole.caffe.caffemodel import encode_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet
from zole.checkpoint import convert_checkpoint, load_any, load_checkpoint, read_checkpoint
from zole.models import build_model

INPUT_SHAPE = (1, 3, 64, 128)


def random_model(arch: str, width: float, seed: int) -> torch.nn.Module:
    """A model with every parameter random, deconvolution biases and mean included (a swapped
    or dropped blob then changes the outputs)."""
    torch.manual_seed(seed)
    model = build_model(arch, width=width)
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if name.endswith(".bias"):
                parameter.normal_(0.0, 0.01)
        model.mean.copy_(torch.tensor([0.37, 0.41, 0.45]).reshape(1, 3, 1, 1)
                         + 0.01 * torch.rand(1, 3, 1, 1))
    return model.eval()


def caffe_net_of(model: torch.nn.Module, *, v1: bool = False) -> CaffeNet:
    """The net a Caffe training of ``model`` would save, built here from the model contract:
    DataAugmentation layers with three blobs, each weighted layer with [weight, bias], and
    blob-less layers (ReLU, Correlation, Concat) in between."""
    rng = np.random.default_rng(1)
    mean = model.mean.detach().numpy().copy()
    # Unknown V1 enum values stand in for the fork's custom types in V1 files.
    aug_type, relu_type, corr_type = (("V1_1001", "ReLU", "V1_1002") if v1 else
                                      ("DataAugmentation", "ReLU", "Correlation1D"))
    layers = []
    for name in ("img0s_aug", "img1s_aug"):
        layers.append(CaffeLayer(name, aug_type, [
            CaffeBlob(np.full((1, 1, 1, 1), 4321.0, np.float32)),
            CaffeBlob(rng.random((1, 3, 6, 10), dtype=np.float32)),
            CaffeBlob(mean.copy())], [name[:5]], [f"{name[:4]}_aug"]))
    for name, caffe_type, module in model.caffe_layers():
        layers.append(CaffeLayer(name, caffe_type, [
            CaffeBlob(module.weight.detach().numpy()), CaffeBlob(module.bias.detach().numpy())],
            [f"{name}_in"], [name]))
        if name == "conv2" and model.arch == "DispNetC":
            layers.append(CaffeLayer("corr", corr_type, [], ["conv2a", "conv2b"], ["corr"]))
        layers.append(CaffeLayer(f"ReLU_{name}", relu_type, [], [name], [name]))
    return CaffeNet(name="DispNetCorr1D", layers=layers, v1=v1)


def bits(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32).view(np.uint32)


@pytest.fixture(scope="module")
def dispnetc():
    model = random_model("DispNetC", 1.0, seed=0)
    torch.manual_seed(1)
    inputs = (torch.rand(INPUT_SHAPE) - 0.4, torch.rand(INPUT_SHAPE) - 0.4)
    with torch.no_grad():
        output = model(*inputs)
    assert torch.isfinite(output).all() and output.std() > 0
    return model, inputs, output


# The forward (2 s for the full DispNetC on 2 CPU cores) runs for the two layer formats; the
# encodings of values only change how blobs are decoded, which the bit-exact checks cover.
@pytest.mark.parametrize("encoding, run_forward", [
    ({"v1": False}, True),
    ({"v1": True, "legacy_shape": True}, True),
    ({"v1": False, "double": True}, False),
    ({"v1": False, "packed": False}, False),
], ids=["current", "v1-legacy-4d", "double-data", "unpacked-floats"])
def test_full_dispnetc_caffemodel_to_pt_to_h5_is_exact(tmp_path, dispnetc, encoding,
                                                       run_forward):
    model, inputs, reference_output = dispnetc
    source = tmp_path / "DispNetCorr1D_CVPR2016.caffemodel"
    data = encode_caffemodel(caffe_net_of(model, v1=encoding["v1"]), **encoding)
    source.write_bytes(data)
    source_sha256 = hashlib.sha256(data).hexdigest()
    del data

    pt = convert_checkpoint(source, tmp_path / "dispnetc.pt")
    contents = read_checkpoint(pt)
    assert contents["config"] == {"arch": "DispNetC", "width": 1.0}
    assert contents["metadata"]["source"] == source.name
    assert contents["metadata"]["source_sha256"] == source_sha256
    expected = model.state_dict()
    assert set(contents["state_dict"]) == set(expected)
    for key, tensor in expected.items():
        assert np.array_equal(bits(contents["state_dict"][key]), bits(tensor)), key
    del contents
    source.unlink()

    converted = load_checkpoint(pt)
    assert not converted.training and converted.arch == "DispNetC"
    assert all(torch.equal(value, expected[key]) for key, value in converted.state_dict().items())
    if run_forward:
        with torch.no_grad():
            assert torch.equal(converted(*inputs), reference_output)
    del converted

    h5 = convert_checkpoint(pt, tmp_path / "dispnetc.caffemodel.h5")
    with h5py.File(h5, "r") as h5file:
        for name, _, module in model.caffe_layers():
            assert np.array_equal(bits(h5file[f"data/{name}/0"][()]), bits(module.weight.detach()))
            assert np.array_equal(bits(h5file[f"data/{name}/1"][()]), bits(module.bias.detach()))
        for name in ("img0s_aug", "img1s_aug"):
            assert np.array_equal(bits(h5file[f"data/{name}/2"][()]), bits(model.mean))
            assert h5file[f"data/{name}/0"].shape == (1, 1, 1, 1)
            assert h5file[f"data/{name}/1"].shape[:2] == (1, 3)


def test_h5_back_to_pt_keeps_every_bit(tmp_path):
    model = random_model("DispNetC", 0.25, seed=3)
    source = tmp_path / "small.caffemodel"
    source.write_bytes(encode_caffemodel(caffe_net_of(model)))
    h5 = convert_checkpoint(source, tmp_path / "small.caffemodel.h5")
    state_dict, config, metadata = load_any(h5)
    assert config == {"arch": "DispNetC", "width": 0.25}
    assert metadata["source_format"] == "caffemodel.h5"
    for key, tensor in model.state_dict().items():
        assert np.array_equal(bits(state_dict[key]), bits(tensor)), key
    # .h5 alone selects the HDF5 format, and a binary .caffemodel can be written too.
    again = convert_checkpoint(h5, tmp_path / "again.h5")
    binary = convert_checkpoint(again, tmp_path / "again.caffemodel")
    state_dict, _, _ = load_any(binary)
    for key, tensor in model.state_dict().items():
        assert np.array_equal(bits(state_dict[key]), bits(tensor)), key


def test_dispnets_is_recognised_by_its_six_channel_conv1(tmp_path):
    model = random_model("DispNetS", 0.25, seed=4)
    source = tmp_path / "DispNet_CVPR2016.caffemodel"
    source.write_bytes(encode_caffemodel(caffe_net_of(model)))
    converted = load_checkpoint(source)
    assert (converted.arch, converted.width) == ("DispNetS", 0.25)
    inputs = (torch.rand(INPUT_SHAPE), torch.rand(INPUT_SHAPE))
    with torch.no_grad():
        assert torch.equal(converted(*inputs), model(*inputs))


# -- files that must be refused -------------------------------------------------------------
@pytest.fixture(scope="module")
def small_net():
    return caffe_net_of(random_model("DispNetC", 0.125, seed=5))


def _write(tmp_path, net: CaffeNet, name="model.caffemodel"):
    path = tmp_path / name
    path.write_bytes(encode_caffemodel(net))
    return path


def test_wrong_shape_missing_layer_and_extra_layer_are_named(tmp_path, small_net):
    net = CaffeNet(name=small_net.name, layers=[layer for layer in small_net.layers
                                                if layer.name != "Convolution5"])
    conv3 = net.layer("conv3")
    net.layers[net.layers.index(conv3)] = CaffeLayer("conv3", "Convolution", [
        CaffeBlob(np.zeros((32, 99, 5, 5), np.float32)), conv3.blobs[1]])
    net.layers.append(CaffeLayer("conv7", "Convolution", [CaffeBlob(np.zeros((3, 3), np.float32))]))
    path = _write(tmp_path, net)
    with pytest.raises(BlobMismatchError) as info:
        load_any(path)
    message = str(info.value)
    assert str(path) in message and "DispNetC(width=0.125)" in message
    assert "missing: Convolution5 (weight" in message
    assert "extra: conv7 (Convolution with 1 blobs)" in message
    assert "conv3 blob 0 (weight): 32x99x5x5 in the file" in message


@pytest.mark.parametrize("drop", ["conv1", "conv_redir"])
def test_net_without_an_architecture_signature_is_refused(tmp_path, small_net, drop):
    net = CaffeNet(layers=[layer for layer in small_net.layers if layer.name != drop])
    with pytest.raises(BlobMismatchError, match=f"no {drop} layer"):
        load_any(_write(tmp_path, net))


def test_truncated_caffemodel_is_refused(tmp_path, small_net):
    data = encode_caffemodel(small_net)
    path = tmp_path / "cut.caffemodel"
    path.write_bytes(data[:len(data) * 2 // 3])
    with pytest.raises(CaffeFormatError, match="truncated") as info:
        load_any(path)
    assert str(path) in str(info.value)
