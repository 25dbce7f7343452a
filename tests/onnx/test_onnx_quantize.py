"""zole.onnx.quantize: the int8 QDQ deploy model runs, stays close to float32, keeps the float
parts float, and its weights come back into a .pt."""
import json

import cv2
import numpy as np
import onnx
import pytest
import torch

from zole.checkpoint import export_checkpoint, load_any, save_checkpoint
from zole.models import build_model
from zole.onnx.export import export_onnx
from zole.onnx.quantize import QUANTIZED_OPS, evaluate_quantization, quantize_int8
from zole.onnx_runtime import META_ARCH, META_QUANTIZATION, StereoSession

PHONE_SIZE = {"height": 64, "width": 96}  # small PhoneStereo pairs: fast calibration


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("int8")
    torch.manual_seed(0)
    model = build_model("DispNetC", width=0.25).eval()
    with torch.no_grad():
        model.mean.fill_(0.45)
        model.Convolution11.weight.mul_(40.0)
    float_model = export_onnx(model, folder / "float.onnx", fold_weights=True)
    int8_model = quantize_int8(float_model, folder / "int8.onnx", calibration_pairs=2,
                               **PHONE_SIZE)
    return model, float_model, int8_model


def test_int8_model_is_standard_qdq_close_to_float(models):
    _, float_model, int8_model = models
    proto = onnx.load(str(int8_model))
    onnx.checker.check_model(proto)
    assert {node.domain for node in proto.graph.node} <= {"", "ai.onnx"}
    ops = [node.op_type for node in proto.graph.node]
    assert ops.count("QuantizeLinear") > 20 and ops.count("DequantizeLinear") > 20
    props = {prop.key: prop.value for prop in proto.metadata_props}
    recipe = json.loads(props[META_QUANTIZATION])
    assert recipe["quantized_ops"] == list(QUANTIZED_OPS) and "2 PhoneStereo" in recipe[
        "calibration"]
    assert props[META_ARCH] == "DispNetC"
    # The preprocessing, resizes, correlation and predict_flow1 stay float32: no int8 tensor
    # is made inside them (QuantizeLinear of one of their tensors then read back in them).
    producers = {out: node for node in proto.graph.node for out in node.output}
    consumers = {}
    for node in proto.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    assert all(node.op_type != "QuantizeLinear" for node in consumers["predict_flow1"])
    assert producers["predict_flow1"].op_type == "Conv"
    for node in proto.graph.node:
        if not node.name.startswith(("deploy/", "/corr/")) or "Quantize" in node.op_type:
            continue
        for name in node.input:
            dequantize = producers.get(name)
            if dequantize is None or dequantize.op_type != "DequantizeLinear":
                continue
            quantize = producers.get(dequantize.input[0])
            source = producers.get(quantize.input[0]) if quantize is not None else None
            assert node.name.startswith("/corr/") and not source.name.startswith(
                ("deploy/", "/corr/")), (node.name, name)  # only conv2's int8 outputs enter
    rng = np.random.default_rng(0)
    left = cv2.resize(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), (120, 90))
    right = np.ascontiguousarray(np.roll(left, -3, axis=1))
    reference = StereoSession(float_model, threads=1).run(left, right)
    got = StereoSession(int8_model, threads=1).run(left, right)
    assert np.abs(reference).max() > 2.0 and not np.array_equal(got, reference)
    assert np.median(np.abs(got - reference)) < 0.05 * np.abs(reference).max()


def test_int8_weights_come_back_within_a_quantisation_step(models):
    model, _, int8_model = models
    state_dict, config, _ = load_any(int8_model)
    assert config == {"arch": "DispNetC", "width": 0.25}
    for key, original in model.state_dict().items():
        if not key.endswith("weight"):
            continue
        restored = state_dict[key]
        # per output channel: symmetric int8, step max|w| / 127 (deconvolution: axis 1)
        axis = 1 if "deconv" in key or "upsample_flow" in key else 0
        peak = original.abs().transpose(0, axis).reshape(original.shape[axis], -1).max(1)[0]
        step = peak / 127.0
        error = (restored - original).abs().transpose(0, axis).reshape(
            original.shape[axis], -1).max(1)[0]
        assert bool((error <= step / 2 + 1e-6).all()), key


def test_export_tool_path_and_evaluation(tmp_path, models):
    model, float_model, int8_model = models
    save_checkpoint(tmp_path / "m.pt", model)
    with pytest.raises(ValueError, match="drop --raw"):
        export_checkpoint(tmp_path / "q.onnx", tmp_path / "m.pt", raw=True, quantize="int8")
    with pytest.raises(ValueError, match="int8 quantisation takes the deploy pipeline"):
        quantize_int8(export_onnx(model, tmp_path / "raw.onnx", raw=True), tmp_path / "q.onnx")
    result = evaluate_quantization(float_model, int8_model, num_pairs=2, **PHONE_SIZE)
    assert result["pairs"] == 2
    assert np.isfinite(result["epe_float32"]) and np.isfinite(result["epe_int8"])
    assert result["seconds_float32"] > 0 and result["seconds_int8"] > 0
