"""zole.onnx.quantize: the int8 QDQ deploy model runs, stays close to float32, keeps the float
parts float, runs its heavy ops as integer kernels, and its weights come back into a .pt."""
import json

import cv2
import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from zole.checkpoint import export_checkpoint, load_any, save_checkpoint
from zole.models import build_model
from zole.onnx.export import export_onnx
from onnx import TensorProto, helper, numpy_helper

from zole.data import PhoneStereo
from zole.onnx.quantize import (DEFAULT_CALIBRATION, DEFAULT_FLOAT_LAYERS, QUANTIZED_OPS,
                                calibrate, calibration_margin, calibration_reader,
                                choose_calibration, int8_accuracy, integer_data_movement,
                                pair_errors, quantizable_layers, quantize_int8,
                                quantize_with_ranges, sensitivity_sweep)
from zole.onnx_runtime import META_ARCH, META_QUANTIZATION, StereoSession, session_options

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
    assert recipe["quantized_ops"] == list(QUANTIZED_OPS)
    assert recipe["calibration"] == f"{DEFAULT_CALIBRATION} on 2 PhoneStereo('train') pairs of 64x96"
    assert props[META_ARCH] == "DispNetC"
    # The preprocessing, the resizes and predict_flow1 stay float32: no int8 tensor is made
    # inside them (a QuantizeLinear of one of their tensors read back in them).
    producers = {out: node for node in proto.graph.node for out in node.output}
    consumers = {}
    for node in proto.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    assert all(node.op_type != "QuantizeLinear" for node in consumers["predict_flow1"])
    assert producers["predict_flow1"].op_type == "Conv"
    for node in proto.graph.node:
        if not node.name.startswith("deploy/") or "Quantize" in node.op_type:
            continue
        for name in node.input:
            dequantize = producers.get(name)
            if dequantize is not None and dequantize.op_type == "DequantizeLinear":
                quantize = producers.get(dequantize.input[0])
                source = producers.get(quantize.input[0]) if quantize is not None else None
                assert not source.name.startswith("deploy/"), (node.name, name)
    # The correlation is quantised (its MatMul reads and writes int8) and no float round trip
    # is left around its Pads (integer_data_movement).
    matmul = next(node for node in proto.graph.node if node.op_type == "MatMul")
    assert matmul.name.startswith("/corr/")
    assert all(producers[name].op_type == "DequantizeLinear" for name in matmul.input)
    assert [node.op_type for node in consumers[matmul.output[0]]] == ["QuantizeLinear"]
    for node in proto.graph.node:
        if node.op_type == "Pad" and node.name.startswith("/corr/"):
            assert producers[node.input[0]].op_type != "DequantizeLinear", node.name
    # its division by the channel count is folded into the scale its readers dequantise with
    assert not any(node.op_type == "Div" and node.name.startswith("/corr/")
                   for node in proto.graph.node)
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


def test_heavy_ops_run_as_integer_kernels(models, tmp_path):
    """What onnxruntime makes of the QDQ model: integer convolutions and correlation MatMul,
    and no float Conv or MatMul left in the network but predict_flow1's and those of
    DEFAULT_FLOAT_LAYERS."""
    _, _, int8_model = models
    options = session_options(threads=1)
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    onnxruntime.InferenceSession(str(int8_model), options, providers=["CPUExecutionProvider"])
    ops = [node.op_type for node in onnx.load(str(tmp_path / "optimized.onnx")).graph.node]
    assert ops.count("QLinearConv") > 20 and ops.count("QLinearMatMul") == 1
    assert ops.count("MatMul") == 0 and ops.count("FusedMatMul") == 0
    scopes = tuple(f"/{layer}/" for layer in DEFAULT_FLOAT_LAYERS)
    kept = sum(node.op_type == "Conv" and node.name.startswith(scopes)
               for node in onnx.load(str(int8_model)).graph.node) if scopes else 0
    assert ops.count("Conv") + ops.count("FusedConv") == 1 + kept  # predict_flow1 + kept


def _pad_round_trip(constant: bool = True) -> onnx.ModelProto:
    """x (uint8) -> DequantizeLinear -> Pad (zeros) -> QuantizeLinear -> DequantizeLinear -> y,
    with a Shape of the first DequantizeLinear's output as a second output."""
    scale = numpy_helper.from_array(np.array(0.25, np.float32), "scale")
    zero = numpy_helper.from_array(np.array(7, np.uint8), "zero")
    pads = numpy_helper.from_array(np.array([0, 2, 0, 3], np.int64), "pads")
    nodes = [helper.make_node("DequantizeLinear", ["x", "scale", "zero"], ["xf"], name="dq"),
             helper.make_node("Pad", ["xf", "pads"], ["pf"], name="pad",
                              mode="constant" if constant else "reflect"),
             helper.make_node("QuantizeLinear", ["pf", "scale", "zero"], ["pq"], name="q"),
             helper.make_node("DequantizeLinear", ["pq", "scale", "zero"], ["y"], name="dq2"),
             helper.make_node("Shape", ["xf"], ["shape"], name="shape")]
    graph = helper.make_graph(
        nodes, "pad", [helper.make_tensor_value_info("x", TensorProto.UINT8, [2, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 9]),
         helper.make_tensor_value_info("shape", TensorProto.INT64, [2])],
        [scale, zero, pads])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=9)


def _run(model: onnx.ModelProto, x: np.ndarray):
    session = onnxruntime.InferenceSession(model.SerializeToString(),
                                           providers=["CPUExecutionProvider"])
    return session.run(None, {"x": x})


def test_integer_data_movement_is_exact():
    x = np.random.default_rng(0).integers(0, 256, (2, 4), dtype=np.uint8)
    model = _pad_round_trip()
    expected = _run(model, x)
    assert integer_data_movement(model) == {"Pad": 1, "Shape": 1, "Div": 0, "Mul": 0}
    onnx.checker.check_model(model)
    ops = [node.op_type for node in model.graph.node]
    assert ops == ["Pad", "DequantizeLinear", "Shape"]  # the float round trip is gone
    got = _run(model, x)
    assert np.abs(expected[0]).max() > 1.0
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    reflect = _pad_round_trip(constant=False)  # not zeros: must stay as it is
    assert integer_data_movement(reflect)["Pad"] == 0
    assert [node.op_type for node in reflect.graph.node].count("QuantizeLinear") == 1


def _division_round_trip(divisor: float) -> onnx.ModelProto:
    """x (uint8) -> DequantizeLinear -> Div by a Constant -> QuantizeLinear (its own scale)
    -> DequantizeLinear -> y, as the quantiser leaves the correlation's division by C."""
    inits = [numpy_helper.from_array(np.array(value, dtype), name) for name, value, dtype in (
        ("s", 0.25, np.float32), ("z", 7, np.uint8), ("s2", 0.01, np.float32),
        ("z2", 3, np.uint8))]
    nodes = [helper.make_node("DequantizeLinear", ["x", "s", "z"], ["xf"], name="dq"),
             helper.make_node("Constant", [], ["c"], name="c",
                              value=numpy_helper.from_array(np.array(divisor, np.float32))),
             helper.make_node("Div", ["xf", "c"], ["d"], name="div"),
             helper.make_node("QuantizeLinear", ["d", "s2", "z2"], ["dq8"], name="q"),
             helper.make_node("DequantizeLinear", ["dq8", "s2", "z2"], ["y"], name="dq2")]
    graph = helper.make_graph(
        nodes, "div", [helper.make_tensor_value_info("x", TensorProto.UINT8, [2, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 4])], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=9)


def test_integer_data_movement_folds_a_division_into_the_scale():
    """The correlation's Div by its channel count between a DequantizeLinear and a
    QuantizeLinear goes; the reader dequantises the first tensor with the scale / C: the float
    value of the Div, without the second rounding (and its clipping)."""
    x = np.arange(8, dtype=np.uint8).reshape(2, 4) * 30
    model = _division_round_trip(32.0)
    rounded = _run(model, x)[0]
    assert integer_data_movement(model)["Div"] == 1
    onnx.checker.check_model(model)
    assert [node.op_type for node in model.graph.node] == ["DequantizeLinear"]
    exact = (x.astype(np.float32) - 7) * np.float32(0.25 / 32.0)
    np.testing.assert_allclose(_run(model, x)[0], exact, rtol=1e-6)
    assert not np.allclose(rounded, exact, rtol=1e-6)  # the round trip did lose precision
    negative = _division_round_trip(-2.0)  # a sign change would flip the order: kept
    assert integer_data_movement(negative)["Div"] == 0


def test_calibration_methods_and_float_layers(models, tmp_path):
    _, float_model, _ = models
    with pytest.raises(ValueError, match="calibration method must be one of"):
        calibrate(float_model, "median", 1, **PHONE_SIZE)
    with pytest.raises(ValueError, match="the percentile must be a number"):
        calibrate(float_model, "percentile:abc", 1, **PHONE_SIZE)
    layers = quantizable_layers(onnx.load(str(float_model)))
    assert layers[:3] == ["conv1", "conv2", "corr"] and "deconv5" in layers
    assert "Convolution10" in layers and "Convolution11" not in layers  # predict_flow1's
    minmax = calibrate(float_model, "minmax", 2, **PHONE_SIZE)
    clipped = calibrate(float_model, "percentile:99.9", 2, **PHONE_SIZE)
    name = "/conv1/Conv_output_0"
    assert clipped[name].range_value[1] < minmax[name].range_value[1]
    path = quantize_with_ranges(float_model, tmp_path / "q.onnx", minmax, ["conv3", "corr"])
    proto = onnx.load(str(path))
    weights = {tensor.name for tensor in proto.graph.initializer}
    assert "conv3.weight" in weights and "conv3.weight_quantized" not in weights
    assert "conv4.weight_quantized" in weights
    producers = {out: node for node in proto.graph.node for out in node.output}
    matmul = next(node for node in proto.graph.node if node.op_type == "MatMul")
    assert not any(producers[name].op_type == "DequantizeLinear" for name in matmul.input)
    assert not any(node.op_type == "QuantizeLinear" and matmul.output[0] in node.input
                   for node in proto.graph.node)
    recipe = json.loads({p.key: p.value for p in proto.metadata_props}[META_QUANTIZATION])
    assert recipe["float_nodes"].endswith("conv3, corr")
    # a layer run once per view (conv1: scopes /conv1/ and /conv1_1/) is kept float32 in both
    stem = quantize_with_ranges(float_model, tmp_path / "stem.onnx", minmax, ["conv1"])
    weights = {tensor.name for tensor in onnx.load(str(stem)).graph.initializer}
    assert "conv1.weight/space_to_depth" in weights and "conv2.weight_quantized" in weights
    assert not any(name.startswith("conv1.weight/space_to_depth_") for name in weights)
    sweep = sensitivity_sweep(float_model, minmax, tmp_path, ["conv1", "corr"], num_pairs=2,
                              size=(64, 96))
    assert sorted(sweep) == ["", "conv1", "corr"] and all(np.isfinite(list(sweep.values())))
    assert len(set(sweep.values())) > 1 and not list(tmp_path.glob("sweep_*"))


def test_channel_alignment_is_the_same_int8_arithmetic(models, tmp_path):
    """The zero channels for MLAS's symmetric int8 convolution (the default) change the
    kernels onnxruntime picks, not the numbers: the same integer sums, requantised alike."""
    _, float_model, _ = models
    ranges = calibrate(float_model, DEFAULT_CALIBRATION, 2, **PHONE_SIZE)
    aligned = quantize_with_ranges(float_model, tmp_path / "aligned.onnx", ranges)
    plain = quantize_with_ranges(float_model, tmp_path / "plain.onnx", ranges,
                                 align_channels=False)
    names = {path: {t.name for t in onnx.load(str(path)).graph.initializer}
             for path in (aligned, plain)}
    assert "conv3.weight/padded_64_97_quantized" in names[aligned]
    assert not any("/padded_" in name for name in names[plain])
    for path, expected in ((aligned, True), (plain, False)):
        props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        assert json.loads(props[META_QUANTIZATION])["channels_aligned"] is expected
    rng = np.random.default_rng(3)
    left = cv2.resize(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), (128, 96))
    right = np.ascontiguousarray(np.roll(left, -4, axis=1))
    reference = StereoSession(plain, threads=1).run(left, right)
    assert np.abs(reference).max() > 2.0
    np.testing.assert_allclose(StereoSession(aligned, threads=1).run(left, right), reference,
                               rtol=0, atol=1e-4)
    restored, plain_weights = load_any(aligned)[0], load_any(plain)[0]
    assert set(restored) == set(plain_weights)
    for key, value in plain_weights.items():
        assert torch.equal(restored[key], value), key


def test_export_tool_path_and_evaluation(tmp_path, models):
    model, float_model, int8_model = models
    save_checkpoint(tmp_path / "m.pt", model)
    with pytest.raises(ValueError, match="drop --raw"):
        export_checkpoint(tmp_path / "q.onnx", tmp_path / "m.pt", raw=True, quantize="int8")
    with pytest.raises(ValueError, match="int8 quantisation takes the deploy pipeline"):
        quantize_int8(export_onnx(model, tmp_path / "raw.onnx", raw=True), tmp_path / "q.onnx")
    # a static-shape export calibrates on PhoneStereo pairs of its own size
    static = export_checkpoint(tmp_path / "s.onnx", tmp_path / "m.pt", size=(64, 128),
                               quantize="int8", calibration_pairs=1)
    recipe = json.loads({p.key: p.value for p in onnx.load(str(static)).metadata_props}
                        [META_QUANTIZATION])
    assert recipe["calibration"].endswith("on 1 PhoneStereo('train') pairs of 64x128")
    weights = {tensor.name for tensor in onnx.load(str(static)).graph.initializer}
    assert all(f"{layer}.bias" in weights for layer in DEFAULT_FLOAT_LAYERS
               if not layer.startswith("upsample"))  # kept float32: no quantised bias
    assert "Convolution4.bias_quantized" not in weights
    # every layer int8 but predict_flow1: Convolution4's weights quantised too
    every = export_checkpoint(tmp_path / "e.onnx", tmp_path / "m.pt", size=(64, 128),
                              quantize="int8", calibration_pairs=1, float_layers=())
    weights = {tensor.name for tensor in onnx.load(str(every)).graph.initializer}
    assert "Convolution4.bias_quantized" in weights
    assert "Convolution11.bias" in weights and "Convolution11.bias_quantized" not in weights
    with pytest.raises(ValueError, match=r"float layers \['conv99'\] are not layers"):
        export_checkpoint(tmp_path / "x.onnx", tmp_path / "m.pt", quantize="int8",
                          calibration_pairs=1, float_layers=["conv99"])
    with pytest.raises(ValueError, match="add --quantize int8"):
        export_checkpoint(tmp_path / "x.onnx", tmp_path / "m.pt", float_layers=["conv1"])
    result = int8_accuracy({"float32": float_model, "int8": int8_model}, "phone", "test",
                           num_pairs=2, size=(64, 96))
    assert result["float32"]["pairs"] == result["int8"]["pairs"] == 2
    assert np.isfinite(result["float32"]["epe"]) and np.isfinite(result["int8"]["epe"])
    assert result["float32"]["epe"] != result["int8"]["epe"]
    errors = pair_errors({"float32": float_model, "int8": int8_model}, "phone", "test",
                         num_pairs=2, size=(64, 96))
    for name, rows in errors.items():  # the pooled EPE of int8_accuracy, pair by pair
        assert rows.shape == (2, 2) and (rows[:, 1] > 0).all()
        assert rows[:, 0].sum() / rows[:, 1].sum() == pytest.approx(result[name]["epe"])


def _errors(epe_per_pair, pixels=1000):
    """P x 2 pair_errors rows of pairs with these EPEs and ``pixels`` valid pixels each."""
    return np.stack([np.asarray(epe_per_pair) * pixels, np.full(len(epe_per_pair), pixels)], 1)


def test_calibration_rule_moves_the_default_only_for_a_resolved_margin():
    rng = np.random.default_rng(0)
    truth = rng.uniform(1.0, 3.0, 192)
    float_errors = _errors(truth)
    # every pair 0.3 px worse under the default, within 0.01 under the other method: resolved
    errors = {"default": _errors(truth + 0.3 + rng.normal(0, 0.01, 192)),
              "other": _errors(truth + rng.normal(0, 0.01, 192))}
    chosen, margins = choose_calibration(float_errors, errors, "default")
    observed, low, high = margins["other"]
    assert chosen == "other" and low < observed < high < 0
    assert observed == pytest.approx(-0.3, abs=0.01)
    assert margins["default"] == (0.0, 0.0, 0.0)
    # a 0.005 px margin (exactly, pooled) drowned in per-pair noise of 0.3 px: the other
    # method is the closest, but not by a margin the pairs resolve, so the default stays
    noise = rng.normal(0, 0.3, 192)
    noise -= noise.mean()
    noisy = {"default": _errors(truth + 0.02 + noise),
             "other": _errors(truth + 0.015 + noise[::-1])}
    chosen, margins = choose_calibration(float_errors, noisy, "default")
    assert margins["other"][0] == pytest.approx(-0.005)
    assert chosen == "default" and margins["other"][1] < 0 < margins["other"][2]
    # the rule resamples the same pairs for the three models and checks they are the same
    assert calibration_margin(float_errors, errors["other"], errors["default"], seed=1) != \
        calibration_margin(float_errors, errors["other"], errors["default"], seed=2)
    with pytest.raises(ValueError, match="same pairs"):
        calibration_margin(float_errors, errors["other"][:10], errors["default"])
    with pytest.raises(ValueError, match="not among"):
        choose_calibration(float_errors, errors, "minmax")


def test_calibration_from_a_folder_of_pairs(models, tmp_path):
    """--calibration-dir: a folder of the user's pairs feeds the calibrator exactly the pairs
    PhoneStereo would (the same ranges from the same pairs written to disk), its first
    calibration_pairs only, and the recipe names the folder."""
    _, float_model, _ = models
    folder = tmp_path / "my_camera"
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
    phone = PhoneStereo("train", num_pairs=3, **PHONE_SIZE)
    for index in range(3):
        for side in ("left", "right"):
            assert cv2.imwrite(str(folder / side / f"pair{index}.png"), phone[index][side])
    reader = calibration_reader(2, folder)
    assert reader.count == 2
    fed = []
    while (batch := reader.get_next()) is not None:
        fed.append(batch)
    assert len(fed) == 2 and fed[0]["left"].shape == (1, 64, 96, 3)
    assert np.array_equal(fed[1]["right"][0], phone[1]["right"])
    from_folder = calibrate(float_model, "minmax", reader=calibration_reader(2, folder))
    from_phone = calibrate(float_model, "minmax", 2, **PHONE_SIZE)
    assert from_folder.keys() == from_phone.keys()
    for name in from_phone.keys():
        assert np.allclose(from_folder[name].range_value, from_phone[name].range_value), name
    int8 = quantize_int8(float_model, tmp_path / "q.onnx", calibration_pairs=5,
                         calibration_dir=folder)
    recipe = json.loads({p.key: p.value for p in onnx.load(str(int8)).metadata_props}
                        [META_QUANTIZATION])
    assert recipe["calibration"] == f"{DEFAULT_CALIBRATION} on 3 pairs of my_camera/"
    (tmp_path / "empty" / "left").mkdir(parents=True)
    (tmp_path / "empty" / "right").mkdir()
    with pytest.raises(FileNotFoundError, match="no stereo pairs found"):
        calibration_reader(2, tmp_path / "empty")
    with pytest.raises(ValueError, match="do not apply to a calibration folder"):
        calibration_reader(2, folder, height=64)
