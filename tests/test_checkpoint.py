"""Our .pt checkpoint: contents, weights_only loading, atomic writing, refusal of bad files."""
import json
import os
import pickle

import numpy as np
import pytest
import torch

import zole.checkpoint as checkpoint
import zole.pt_format as pt_format
from zole.checkpoint import (CHECKPOINT_FORMAT, CheckpointError, NonFiniteWeightsError, load_any,
                             load_checkpoint, read_checkpoint, save_any, save_checkpoint)
from zole.models import build_model

WIDTH = 0.125


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    net = build_model("DispNetC", width=WIDTH)
    with torch.no_grad():
        net.mean.copy_(torch.tensor([[0.31, 0.42, 0.53], [0.33, 0.41, 0.56]]).reshape(2, 3, 1, 1))
    return net.eval()


def _only_plain_types(value) -> bool:
    if isinstance(value, dict):
        return all(isinstance(key, str) and _only_plain_types(item) for key, item in value.items())
    if isinstance(value, list):
        return all(_only_plain_types(item) for item in value)
    return isinstance(value, (torch.Tensor, str, int, float, bool))


def test_contents_and_weights_only_loading(tmp_path, model):
    path = save_checkpoint(tmp_path / "m.pt", model, metadata={
        "source": "test", "training": "none", "crop": (384, 768), "lr": np.float64(5e-5)})
    contents = torch.load(path, weights_only=True)
    assert _only_plain_types(contents)
    assert contents["format"] == CHECKPOINT_FORMAT and contents["format_version"] == 2
    assert contents["config"] == {"arch": "DispNetC", "width": WIDTH}
    assert contents["mean"] == pytest.approx([0.31, 0.42, 0.53], abs=1e-7)
    assert contents["mean_right"] == pytest.approx([0.33, 0.41, 0.56], abs=1e-7)
    assert [contents["mean"], contents["mean_right"]] == model.mean.reshape(2, 3).tolist()
    metadata = contents["metadata"]
    assert (metadata["source"], metadata["training"], metadata["crop"]) == ("test", "none",
                                                                            [384, 768])
    assert type(metadata["lr"]) is float and metadata["lr"] == 5e-5
    assert metadata["zole_version"] and metadata["created"].endswith("+00:00")
    assert set(contents["state_dict"]) == set(model.state_dict())
    assert all(torch.equal(contents["state_dict"][key], value)
               for key, value in model.state_dict().items())


def test_round_trip_gives_an_equal_model_in_eval_mode(tmp_path, model):
    path = save_checkpoint(tmp_path / "m.pt", model)
    loaded = load_checkpoint(path)
    assert not loaded.training and (loaded.arch, loaded.width) == ("DispNetC", WIDTH)
    # Frozen deconvolution biases stay frozen (lr_mult 0), the rest can be fine-tuned.
    assert [p.requires_grad for p in loaded.parameters()] == \
        [p.requires_grad for p in model.parameters()]
    assert any(p.requires_grad for p in loaded.parameters())
    inputs = (torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128))
    with torch.no_grad():
        assert torch.equal(loaded(*inputs), model(*inputs))
    state_dict, config, metadata = load_any(path)
    assert config == {"arch": "DispNetC", "width": WIDTH} and metadata["source"] == "unspecified"


def test_metadata_must_stay_loadable_with_weights_only(tmp_path, model):
    with pytest.raises(TypeError, match=r"metadata.path is a PosixPath"):
        save_checkpoint(tmp_path / "m.pt", model, metadata={"path": tmp_path})
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_no_partial_file_and_keeps_the_old_one(tmp_path, model, monkeypatch):
    path = tmp_path / "m.pt"
    path.write_bytes(b"previous checkpoint")

    def save_half_then_fail(obj, target):
        with open(target, "wb") as handle:
            handle.write(b"PK\x03\x04 half a zip")
        raise OSError("No space left on device")

    monkeypatch.setattr(torch, "save", save_half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, model)
    assert path.read_bytes() == b"previous checkpoint"
    assert [entry.name for entry in tmp_path.iterdir()] == ["m.pt"]


def test_write_into_a_missing_directory_fails_clearly(tmp_path, model):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_checkpoint(tmp_path / "absent" / "m.pt", model)


def _foreign(tmp_path, name, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("name, data", [
    ("empty.pt", b""),
    ("image.pt", b"\x89PNG\r\n\x1a\n" + bytes(200)),
    ("config.pt", json.dumps({"format": "zole-checkpoint"}).encode()),
    ("random.pt", bytes(range(256)) * 8),
], ids=["empty", "png", "json", "random"])
def test_foreign_files_are_refused_naming_the_file(tmp_path, name, data):
    path = _foreign(tmp_path, name, data)
    with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint") as info:
        read_checkpoint(path)
    assert str(path) in str(info.value)


def test_truncated_checkpoint_is_refused(tmp_path, model):
    path = save_checkpoint(tmp_path / "m.pt", model)
    data = path.read_bytes()
    for fraction in (0.2, 0.5, 0.99):
        cut = _foreign(tmp_path, "cut.pt", data[:int(len(data) * fraction)])
        with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint"):
            read_checkpoint(cut)


def _saved(tmp_path, obj):
    path = tmp_path / "other.pt"
    torch.save(obj, path)
    return path


def _valid_contents(model):
    return pt_format._checkpoint_dict(model.state_dict(), {"arch": "DispNetC", "width": WIDTH},
                                      {})


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["state_dict"], "bare state_dict"),
    (lambda c: {**c, "format": "other"}, "not a zole checkpoint"),
    (lambda c: {**c, "format_version": 3}, "format_version 3 was written by a newer zole"),
    (lambda c: {k: v for k, v in c.items() if k != "metadata"}, r"lacks \['metadata'\]"),
    (lambda c: {k: v for k, v in c.items() if k != "mean_right"}, r"lacks \['mean_right'\]"),
    (lambda c: {**c, "mean": [0.0, 0.0, 0.0]}, "disagree with state_dict"),
    (lambda c: {**c, "mean_right": c["mean"]}, "disagree with state_dict"),
    (lambda c: {**c, "format_version": 1}, "disagree with state_dict"),  # v1: one mean
    (lambda c: {**c, "config": {"arch": "DispNetC"}}, "number 'width'"),
    (lambda c: [1, 2], "holds a list"),
], ids=["bare", "format", "version", "missing-key", "missing-right-mean", "mean", "right-mean",
        "version-1-with-two-means", "config", "list"])
def test_other_pytorch_files_are_refused(tmp_path, model, edit, message):
    with pytest.raises(CheckpointError, match=message):
        read_checkpoint(_saved(tmp_path, edit(_valid_contents(model))))


def test_pickled_code_is_refused_by_weights_only_loading(tmp_path):
    path = tmp_path / "evil.pt"
    with open(path, "wb") as handle:
        pickle.dump({"format": CHECKPOINT_FORMAT, "call": os.getcwd}, handle, protocol=2)
    with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint"):
        read_checkpoint(path)


def test_state_dict_that_does_not_fit_its_config_is_refused(tmp_path, model):
    contents = _valid_contents(model)
    contents["config"]["width"] = 0.25
    with pytest.raises(CheckpointError, match=r"does not match DispNetC\(width=0.25\): .*"
                                              r"conv1.weight: 8x3x7x7 in the file"):
        load_any(_saved(tmp_path, contents))


def test_state_dict_of_another_dtype_is_refused(tmp_path, model):
    contents = _valid_contents(model)
    contents["state_dict"]["conv1.weight"] = contents["state_dict"]["conv1.weight"].half()
    with pytest.raises(CheckpointError, match="conv1.weight: dtype torch.float16 in the file, "
                                              "torch.float32 in the model"):
        load_any(_saved(tmp_path, contents))


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such checkpoint file"):
        read_checkpoint(tmp_path / "absent.pt")
    with pytest.raises(CheckpointError, match=r"unknown checkpoint extension \(known: .pt, "
                                              r".caffemodel, .caffemodel.h5, .h5"):
        load_any(tmp_path / "weights.tflite")


def test_save_any_refuses_a_state_dict_of_another_model(tmp_path, model):
    state_dict = dict(model.state_dict())
    del state_dict["conv2.bias"]
    with pytest.raises(CheckpointError, match="1 missing: conv2.bias"):
        save_any(tmp_path / "m.pt", state_dict, {"arch": "DispNetC", "width": WIDTH})


def test_non_finite_weights_are_refused_at_load_and_save(tmp_path, model):
    broken = build_model("DispNetC", width=WIDTH)
    broken.load_state_dict(model.state_dict())
    with torch.no_grad():
        broken.conv3_1.weight.view(-1)[:12] = float("nan")
        broken.deconv2.bias[0] = float("inf")
    path = save_checkpoint(tmp_path / "nan.pt", broken)  # what a diverged training writes
    for load in (load_any, load_checkpoint):
        with pytest.raises(NonFiniteWeightsError, match=r"conv3_1.weight contains 12 NaN/inf "
                                                        r"values .*; deconv2.bias contains 1 "):
            load(path)
    with pytest.raises(NonFiniteWeightsError, match="conv3_1.weight contains 12"):
        save_any(tmp_path / "out.caffemodel", broken.state_dict(),
                 {"arch": "DispNetC", "width": WIDTH})
    assert not (tmp_path / "out.caffemodel").exists()
    assert issubclass(NonFiniteWeightsError, CheckpointError)  # one line, exit 2 in the tools


def test_no_path_means_the_shipped_checkpoint(tmp_path, model, monkeypatch):
    monkeypatch.setattr(checkpoint, "DEFAULT_CHECKPOINT", tmp_path / "zole_dispnetc.pt")
    with pytest.raises(FileNotFoundError, match="no shipped checkpoint exists yet"):
        load_checkpoint()
    save_checkpoint(tmp_path / "zole_dispnetc.pt", model)
    assert torch.equal(load_checkpoint().conv1.weight, model.conv1.weight)


def test_default_checkpoint_lives_in_the_package():
    assert checkpoint.DEFAULT_CHECKPOINT.parent == \
        checkpoint.Path(checkpoint.__file__).resolve().parent / "weights"
    assert checkpoint.DEFAULT_CHECKPOINT.suffix == ".pt"
