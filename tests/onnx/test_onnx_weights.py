"""ONNX as a checkpoint format: .pt -> .onnx -> .pt is exact, the converter tool takes .onnx
both ways, and bad files are refused with messages that name them."""
import runpy
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import helper, numpy_helper

from zole.checkpoint import (CheckpointError, convert_checkpoint, load_any, read_checkpoint,
                             save_checkpoint)
from zole.models import build_model
from zole.onnx.export import META_MEAN_RIGHT, export_onnx, set_metadata
from zole.onnx.weights import read_onnx_weights
from zole.onnx_runtime import META_MEAN

CONVERTER = Path(__file__).resolve().parents[2] / "tools" / "convert_checkpoint.py"


def _model(arch, width=0.125, seed=0):
    torch.manual_seed(seed)
    model = build_model(arch, width=width)
    with torch.no_grad():
        model.mean.copy_(torch.rand(2, 3, 1, 1))  # each image its own mean
        for name, parameter in model.named_parameters():
            if name.endswith("bias"):
                parameter.normal_()
    return model


@pytest.mark.parametrize("arch", ["DispNetC", "DispNetS"])
def test_pt_onnx_pt_is_bit_exact(tmp_path, arch):
    model = _model(arch)
    save_checkpoint(tmp_path / "a.pt", model, {"source": "unit test", "training": "none"})
    convert_checkpoint(tmp_path / "a.pt", tmp_path / "a.onnx")
    convert_checkpoint(tmp_path / "a.onnx", tmp_path / "b.pt")
    before, after = read_checkpoint(tmp_path / "a.pt"), read_checkpoint(tmp_path / "b.pt")
    assert after["config"] == before["config"] == {"arch": arch, "width": 0.125}
    assert after["mean"] == before["mean"] and after["mean_right"] == before["mean_right"]
    assert after["mean"] != after["mean_right"]
    assert list(after["state_dict"]) == list(before["state_dict"])
    for key, value in before["state_dict"].items():
        assert torch.equal(after["state_dict"][key], value), key
    assert after["metadata"]["source"] == "unit test"


def test_raw_export_reads_back_with_the_mean_from_metadata(tmp_path):
    model = _model("DispNetC", seed=1)
    export_onnx(model, tmp_path / "raw.onnx", raw=True)
    state_dict, config, _ = load_any(tmp_path / "raw.onnx")
    assert config == {"arch": "DispNetC", "width": 0.125}
    for key, value in model.state_dict().items():
        assert torch.equal(state_dict[key], value), key


def test_converter_tool_writes_onnx(tmp_path, capsys):
    save_checkpoint(tmp_path / "a.pt", _model("DispNetC", seed=2))
    main = runpy.run_path(str(CONVERTER), run_name="convert_checkpoint")["main"]
    assert main([str(tmp_path / "a.pt"), str(tmp_path / "a.onnx")]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'a.onnx'}"
    onnx.checker.check_model(onnx.load(str(tmp_path / "a.onnx")))
    assert main([str(tmp_path / "absent.onnx"), str(tmp_path / "b.pt")]) == 2
    assert "absent.onnx: no such ONNX model file" in capsys.readouterr().err


def test_quantized_weights_are_dequantized(tmp_path):
    """A QDQ model's ``X_quantized`` initializers read back as (q - zero_point) x scale."""
    model = _model("DispNetS", seed=3)
    path = export_onnx(model, tmp_path / "m.onnx", raw=True)
    proto = onnx.load(str(path))
    weight = numpy_helper.to_array(next(t for t in proto.graph.initializer
                                        if t.name == "conv2.weight"))
    scale = np.abs(weight).reshape(weight.shape[0], -1).max(1) / 127
    quantized = np.round(weight / scale[:, None, None, None]).astype(np.int8)
    kept = [t for t in proto.graph.initializer if t.name != "conv2.weight"]
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept + [
        numpy_helper.from_array(quantized, "conv2.weight_quantized"),
        numpy_helper.from_array(scale.astype(np.float32), "conv2.weight_scale"),
        numpy_helper.from_array(np.zeros(weight.shape[0], np.int8), "conv2.weight_zero_point")])
    proto.graph.node.insert(0, helper.make_node(
        "DequantizeLinear", ["conv2.weight_quantized", "conv2.weight_scale",
                             "conv2.weight_zero_point"], ["conv2.weight"], axis=0))
    onnx.save(proto, str(tmp_path / "q.onnx"))
    state_dict, _, _ = read_onnx_weights(tmp_path / "q.onnx")
    restored = state_dict["conv2.weight"].numpy()
    assert np.abs(restored - weight).max() <= scale.max() / 2 + 1e-7
    assert not np.array_equal(restored, weight)  # it is the quantised weight, not a copy


def test_bad_onnx_files_are_refused(tmp_path):
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07not a model at all" * 8)
    with pytest.raises(CheckpointError, match="junk.onnx: not a readable ONNX model"):
        load_any(tmp_path / "junk.onnx")
    model = _model("DispNetC", seed=4)
    path = export_onnx(model, tmp_path / "m.onnx", raw=True)
    proto = onnx.load(str(path))
    set_metadata(proto, {META_MEAN: "[0.1, 0.2, 0.3]"})
    onnx.save(proto, str(tmp_path / "mean.onnx"))
    state_dict, _, _ = load_any(tmp_path / "mean.onnx")  # raw: the metadata is the mean
    assert state_dict["mean"][0].reshape(-1).tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert torch.equal(state_dict["mean"][1], model.mean[1])
    deploy = onnx.load(str(export_onnx(model, tmp_path / "d.onnx")))
    set_metadata(deploy, {META_MEAN: "[0.1, 0.2, 0.3]"})
    onnx.save(deploy, str(tmp_path / "disagree.onnx"))
    with pytest.raises(CheckpointError, match="disagrees with the graph's mean initializer"):
        load_any(tmp_path / "disagree.onnx")
    del proto.metadata_props[:]
    onnx.save(proto, str(tmp_path / "foreign.onnx"))
    with pytest.raises(CheckpointError, match="metadata_props lack"):
        load_any(tmp_path / "foreign.onnx")
    kept = [t for t in deploy.graph.initializer if t.name != "conv3.weight"]
    del deploy.graph.initializer[:]
    deploy.graph.initializer.extend(kept)
    set_metadata(deploy, {META_MEAN: json_mean(model)})
    onnx.save(deploy, str(tmp_path / "missing.onnx"))
    with pytest.raises(CheckpointError, match="1 missing: conv3.weight"):
        load_any(tmp_path / "missing.onnx")


def test_a_model_written_with_one_mean_reads_it_for_both_images(tmp_path):
    model = _model("DispNetC", seed=5)
    proto = onnx.load(str(export_onnx(model, tmp_path / "d.onnx")))
    # as exported before the right image had its own mean: no META_MEAN_RIGHT, a 1x3x1x1 mean
    kept = [prop for prop in proto.metadata_props if prop.key != META_MEAN_RIGHT]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    mean = next(t for t in proto.graph.initializer if t.name == "mean")
    mean.CopyFrom(numpy_helper.from_array(model.mean[:1].numpy(), "mean"))
    set_metadata(proto, {META_MEAN: json_mean(model)})
    onnx.save(proto, str(tmp_path / "old.onnx"))
    state_dict, _, _ = load_any(tmp_path / "old.onnx")
    assert torch.equal(state_dict["mean"], model.mean[:1].expand(2, 3, 1, 1))


def json_mean(model):
    return str([float(v) for v in model.mean[0].reshape(-1).tolist()])
