"""Caffe checkpoints of the real DispNetC, written here in wire format, through the converter.

caffemodel (every encoding Caffe has used) -> .pt -> .caffemodel.h5 / .caffemodel must be
bit-exact, the two images' means included, and the converted model must compute exactly what
the model the weights came from computes. Legacy V1 nets without a mean take ``mean=``.
"""
import hashlib

import h5py
import numpy as np
import pytest
import torch

from zole.caffe.caffemodel import encode_caffemodel, read_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.hdf5 import read_caffe_hdf5
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet
from zole.checkpoint import (CheckpointError, NonFiniteWeightsError, convert_checkpoint,
                             load_any, load_checkpoint, read_checkpoint)
from zole.models import build_model

INPUT_SHAPE = (1, 3, 64, 128)


def random_model(arch: str, width: float, seed: int) -> torch.nn.Module:
    """A model with every parameter random, deconvolution biases and means included (a swapped
    or dropped blob then changes the outputs); the right image's mean differs from the left's
    by more than Caffe's two estimates usually do."""
    torch.manual_seed(seed)
    model = build_model(arch, width=width)
    with torch.no_grad():
        for name, parameter in model.named_parameters():
            if name.endswith(".bias"):
                parameter.normal_(0.0, 0.01)
        model.mean.copy_(torch.tensor([0.37, 0.41, 0.45]).reshape(1, 3, 1, 1)
                         + 0.01 * torch.rand(1, 3, 1, 1))
        model.mean[1] += 0.05 + 0.01 * torch.rand(3, 1, 1)
    return model.eval()


def caffe_net_of(model: torch.nn.Module, *, v1: bool = False,
                 augmentation: bool = True) -> CaffeNet:
    """The net a Caffe training of ``model`` would save, built here from the model contract:
    DataAugmentation layers with three blobs (blob 2: row 0 of the model's mean for img0s_aug,
    row 1 for img1s_aug; none without ``augmentation``), each weighted layer with [weight,
    bias], and blob-less layers (ReLU, Correlation, Concat) in between."""
    rng = np.random.default_rng(1)
    means = model.mean.detach().numpy().copy()
    # Unknown V1 enum values stand in for the fork's custom types in V1 files.
    aug_type, relu_type, corr_type = (("V1_1001", "ReLU", "V1_1002") if v1 else
                                      ("DataAugmentation", "ReLU", "Correlation1D"))
    layers = []
    for row, name in enumerate(("img0s_aug", "img1s_aug") if augmentation else ()):
        layers.append(CaffeLayer(name, aug_type, [
            CaffeBlob(np.full((1, 1, 1, 1), 4321.0, np.float32)),
            CaffeBlob(rng.random((1, 3, 6, 10), dtype=np.float32)),
            CaffeBlob(means[row:row + 1].copy())], [name[:5]], [f"{name[:4]}_aug"]))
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
        for row, name in enumerate(("img0s_aug", "img1s_aug")):
            assert np.array_equal(bits(h5file[f"data/{name}/2"][()]),
                                  bits(model.mean[row:row + 1]))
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


# -- two means: each image's own, through every format -----------------------------------------
def _loaded_blobs(net: CaffeNet):
    """Every blob the converter reads: [weight, bias] of each weighted layer, blob 2 of each
    DataAugmentation layer, by layer name."""
    return {layer.name: ([layer.blobs[2]] if layer.name.endswith("s_aug") else layer.blobs)
            for layer in net.layers if layer.blobs}


def test_two_different_means_survive_pt_caffemodel_and_h5_bit_exactly(tmp_path):
    model = random_model("DispNetC", 0.25, seed=6)
    assert (model.mean[1] - model.mean[0]).abs().min() > 0.04  # refused before: 0.01 at most
    source_net = caffe_net_of(model)
    source = tmp_path / "two_means.caffemodel"
    source.write_bytes(encode_caffemodel(source_net))
    pt = convert_checkpoint(source, tmp_path / "two_means.pt")
    contents = read_checkpoint(pt)
    assert contents["mean"] == model.mean[0].reshape(-1).tolist()
    assert contents["mean_right"] == model.mean[1].reshape(-1).tolist()
    expected = _loaded_blobs(source_net)
    for written in (convert_checkpoint(pt, tmp_path / "back.caffemodel"),
                    convert_checkpoint(pt, tmp_path / "back.caffemodel.h5")):
        net = (read_caffemodel if written.suffix == ".caffemodel" else read_caffe_hdf5)(written)
        got = _loaded_blobs(net)
        assert set(got) == set(expected), written
        for name, blobs in expected.items():
            assert len(got[name]) == len(blobs), name
            for mine, theirs in zip(got[name], blobs):
                assert mine.shape == theirs.shape and np.array_equal(
                    bits(mine.data), bits(theirs.data)), (written.name, name)
    # The model subtracts each image's mean from that image.
    converted = load_checkpoint(pt)
    image = torch.rand(1, 3, 64, 64) * 255
    assert torch.equal(converted.preprocess(image, "left"), image * (1 / 255) - model.mean[0:1])
    assert torch.equal(converted.preprocess(image, "right"), image * (1 / 255) - model.mean[1:2])


def test_a_single_mean_pt_of_format_version_1_loads_with_that_mean_for_both(tmp_path):
    model = random_model("DispNetC", 0.125, seed=7)
    state_dict = model.state_dict()
    state_dict["mean"] = state_dict["mean"][:1].clone()
    old = {"format": "zole-checkpoint", "format_version": 1,
           "config": {"arch": "DispNetC", "width": 0.125}, "state_dict": state_dict,
           "mean": state_dict["mean"].reshape(-1).tolist(), "metadata": {"source": "v1"}}
    torch.save(old, tmp_path / "v1.pt")
    contents = read_checkpoint(tmp_path / "v1.pt")
    assert contents["mean_right"] == contents["mean"] == old["mean"]
    loaded = load_checkpoint(tmp_path / "v1.pt")
    assert torch.equal(loaded.mean, state_dict["mean"].expand(2, 3, 1, 1))
    # and a bare single-mean state_dict loads into a model as well
    fresh = build_model("DispNetC", 0.125)
    fresh.load_state_dict(state_dict)
    assert torch.equal(fresh.mean, loaded.mean)


# -- legacy V1 nets without DataAugmentation: --mean ------------------------------------------
def test_legacy_v1_net_without_a_mean_converts_with_a_given_mean(tmp_path):
    model = random_model("DispNetC", 0.125, seed=8)
    source = tmp_path / "legacy.caffemodel"
    source.write_bytes(encode_caffemodel(caffe_net_of(model, v1=True, augmentation=False),
                                         v1=True))
    assert read_caffemodel(source).v1
    with pytest.raises(BlobMismatchError) as info:
        convert_checkpoint(source, tmp_path / "legacy.pt")
    assert str(info.value) == (f"{source} has no DataAugmentation mean (a legacy V1 net?); "
                               "pass --mean B G R (per-channel mean of both images, BGR, 0..1)")
    assert not (tmp_path / "legacy.pt").exists()
    pt = convert_checkpoint(source, tmp_path / "legacy.pt", mean=(0.375, 0.4375, 0.5))
    contents = read_checkpoint(pt)
    assert contents["mean"] == contents["mean_right"] == [0.375, 0.4375, 0.5]
    assert contents["metadata"]["mean_given"] == [0.375, 0.4375, 0.5]
    for key, tensor in model.state_dict().items():
        if key != "mean":
            assert np.array_equal(bits(contents["state_dict"][key]), bits(tensor)), key
    # --mean is for files without one
    with pytest.raises(CheckpointError, match="--mean is for Caffe models without"):
        convert_checkpoint(pt, tmp_path / "again.pt", mean=(0.4, 0.4, 0.4))
    with pytest.raises(BlobMismatchError, match="drop --mean"):
        convert_checkpoint(convert_checkpoint(pt, tmp_path / "with_mean.caffemodel"),
                           tmp_path / "again.pt", mean=(0.4, 0.4, 0.4))


# -- weights that are not finite --------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".caffemodel", ".caffemodel.h5", ".pt"])
def test_non_finite_weights_are_refused_at_load_and_convert(tmp_path, suffix):
    model = random_model("DispNetC", 0.125, seed=9)
    net = caffe_net_of(model)
    weight = net.layer("conv3_1").blobs[0].data.copy()
    weight.reshape(-1)[:12] = [np.nan] * 7 + [np.inf] * 3 + [-np.inf] * 2
    net.layer("conv3_1").blobs[0].data = weight
    net.layer("img1s_aug").blobs[2].data = np.full((1, 3, 1, 1), np.nan, np.float32)
    caffemodel = tmp_path / "nan.caffemodel"
    caffemodel.write_bytes(encode_caffemodel(net))
    if suffix == ".caffemodel":
        path = caffemodel
    else:  # written around the checks, as a damaged file or another tool would
        path = _write_unchecked(net, model, tmp_path / f"nan{suffix}")
    for load in (load_any, load_checkpoint,
                 lambda p: convert_checkpoint(p, tmp_path / "out.pt"),
                 lambda p: convert_checkpoint(p, tmp_path / "out.onnx")):
        with pytest.raises(NonFiniteWeightsError) as info:
            load(path)
        message = str(info.value)
        assert "\n" not in message and str(path) in message
        assert "conv3_1.weight contains 12 NaN/inf values" in message
        assert "mean contains 3 NaN/inf values" in message
    assert not (tmp_path / "out.pt").exists() and not (tmp_path / "out.onnx").exists()


def _write_unchecked(net: CaffeNet, model, path):
    """``net``'s weights in ``path``'s format, without the writers' finiteness check."""
    from zole.caffe.hdf5 import write_caffe_hdf5
    from zole.pt_format import _checkpoint_dict
    if path.name.endswith(".h5"):
        write_caffe_hdf5(path, net)
        return path
    state_dict = {f"{layer.name}.{param}": torch.from_numpy(layer.blobs[index].data.copy())
                  for layer in net.layers if not layer.name.endswith("s_aug")
                  for index, param in enumerate(("weight", "bias")) if layer.blobs}
    state_dict["mean"] = torch.from_numpy(np.concatenate(
        [net.layer(name).blobs[2].data for name in ("img0s_aug", "img1s_aug")]))
    torch.save(_checkpoint_dict(state_dict, {"arch": model.arch, "width": model.width}, {}),
               path)
    return path
