"""zole.onnx.export: the deploy pipeline in onnxruntime against zole.inference.predict, at sizes
other than the traced one (and not multiples of 64), the graph it writes and its metadata."""
import json

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from zole.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
from zole.inference import predict
from zole.models import build_model
from zole.onnx.export import TRACE_SIZE, export_network, export_onnx
from zole.onnx.pipeline import RESIZE_ATTRIBUTES
from zole.onnx_runtime import (DEPLOY_INPUTS, DEPLOY_OUTPUT, GRAPH_DEPLOY, GRAPH_RAW, META_ARCH,
                               META_GRAPH, META_MEAN, META_PROVENANCE, META_WIDTH, RAW_INPUTS,
                               StereoSession)

TOLERANCE_PX = 1e-3  # max |onnxruntime - PyTorch| disparity


def realistic_model(arch="DispNetC", width=0.25, seed=0, peak=25.0):
    """A random model with a non-zero mean and biases whose disparities reach about ``peak``
    px (PhoneStereo's range at 320 px), so that the tolerance in px means something. (A random
    net is badly conditioned: at a 50 px peak, PyTorch float32 itself is 5e-4 px off float64.)"""
    torch.manual_seed(seed)
    model = build_model(arch, width=width).eval()
    with torch.no_grad():
        model.mean.copy_(torch.tensor([0.41, 0.45, 0.48]).reshape(1, 3, 1, 1))
        for name, parameter in model.named_parameters():
            if name.endswith("bias"):
                parameter.normal_(0.0, 0.05)
        left, right = stereo_pair(64, 96, seed=seed)
        scale = peak / float(np.abs(predict(model, left, right)).max())
        model.Convolution11.weight.mul_(scale)
        model.Convolution11.bias.mul_(scale)
    return model


def stereo_pair(height, width, seed=0, shift=4):
    """A textured pair (noise at 1/3 resolution, enlarged: camera-like edges, not
    independent pixels), the right view shifted by ``shift`` px."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (max(2, height // 3), max(2, width // 3), 3), dtype=np.uint8)
    left = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    return left, np.ascontiguousarray(np.roll(left, -shift, axis=1))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    model = realistic_model()
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "deploy.onnx",
                       metadata={"source": "test", "training": "none"})
    return model, path, StereoSession(path, threads=1)


# (H, W): not multiples of 64; under 32 px (predict_flow1, 32 x 32, then shrinks to the input
# size: antialias); one axis shrinking (24 < 32) and the other growing; a multiple of 64 other
# than TRACE_SIZE.
@pytest.mark.parametrize("size", [(100, 141), (20, 28), (24, 150), (64, 256)])
def test_deploy_pipeline_matches_pytorch(exported, size):
    model, _, session = exported
    assert size != TRACE_SIZE
    left, right = stereo_pair(*size, seed=size[1])
    expected = predict(model, left, right)
    got = session.run(left, right)
    assert got.shape == size and got.dtype == np.float32
    assert np.abs(expected).max() > 5.0  # non-trivial disparities
    assert np.abs(got - expected).max() < TOLERANCE_PX


def test_batch_of_pairs(exported):
    model, _, session = exported
    lefts, rights = zip(*(stereo_pair(72, 90, seed=seed) for seed in (1, 2)))
    lefts, rights = np.stack(lefts), np.stack(rights)
    got = session.session.run([DEPLOY_OUTPUT], {DEPLOY_INPUTS[0]: lefts,
                                                DEPLOY_INPUTS[1]: rights})[0]
    assert got.shape == (2, 72, 90)
    assert np.abs(got - predict(model, lefts, rights)).max() < TOLERANCE_PX


def test_graph_is_standard_onnx_with_metadata(exported):
    model, path, _ = exported
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    assert {node.domain for node in proto.graph.node} <= {"", "ai.onnx"}
    assert [item.name for item in proto.graph.input] == list(DEPLOY_INPUTS)
    assert proto.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8
    assert [item.name for item in proto.graph.output] == [DEPLOY_OUTPUT]
    # every weight under its state_dict name, the mean included
    assert {tensor.name for tensor in proto.graph.initializer} == set(model.state_dict())
    ops = [node.op_type for node in proto.graph.node]
    correlation = [node.op_type for node in proto.graph.node if node.name.startswith("/corr/")]
    # Correlation1D is one MatMul for all 81 displacements, no per-displacement chains
    assert ops.count("MatMul") == correlation.count("MatMul") == 1
    assert correlation.count("Slice") <= 3 and correlation.count("Mul") <= 4
    resizes = [node for node in proto.graph.node if node.op_type == "Resize"]
    assert len(resizes) == 3
    for node in resizes:
        attributes = {attr.name: onnx.helper.get_attribute_value(attr) for attr in node.attribute}
        assert {key: (value.decode() if isinstance(value, bytes) else value)
                for key, value in attributes.items()} == RESIZE_ATTRIBUTES
    props = {prop.key: prop.value for prop in proto.metadata_props}
    assert props[META_GRAPH] == GRAPH_DEPLOY and props[META_ARCH] == "DispNetC"
    assert json.loads(props[META_WIDTH]) == 0.25
    assert json.loads(props[META_MEAN]) == model.mean.reshape(-1).tolist()
    assert json.loads(props[META_PROVENANCE]) == {"source": "test", "training": "none"}


def test_raw_network_matches_the_forward(tmp_path):
    model = realistic_model("DispNetS", width=0.125, seed=3)
    path = export_onnx(model, tmp_path / "raw.onnx", raw=True, opset=17)
    proto = onnx.load(str(path))
    assert [item.name for item in proto.graph.input] == list(RAW_INPUTS)
    props = {prop.key: prop.value for prop in proto.metadata_props}
    assert props[META_GRAPH] == GRAPH_RAW
    assert {t.name for t in proto.graph.initializer} == set(model.state_dict()) - {"mean"}
    torch.manual_seed(4)
    img0, img1 = torch.randn(2, 3, 64, 128), torch.randn(2, 3, 64, 128)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"img0": img0.numpy(), "img1": img1.numpy()})[0]
    with torch.no_grad():
        expected = model(img0, img1).numpy()
    assert np.abs(got - expected).max() < TOLERANCE_PX
    with pytest.raises(ValueError, match="bare-network"):
        StereoSession(path)


def test_static_shape_export(tmp_path):
    model = realistic_model(width=0.125, seed=5)
    path = export_onnx(model, tmp_path / "static.onnx", size=(90, 120))
    session = StereoSession(path, threads=1)
    assert session.input_shape == [1, 90, 120, 3]
    left, right = stereo_pair(90, 120, seed=6)
    assert np.abs(session.run(left, right) - predict(model, left, right)).max() < TOLERANCE_PX
    with pytest.raises(ValueError, match=r"exported for 90 x 120 \(H x W\) images only"):
        session.run(*stereo_pair(64, 64))


def test_bad_export_arguments(tmp_path):
    model = build_model("DispNetC", width=0.125)
    with pytest.raises(ValueError, match="opset >= 18"):
        export_onnx(model, tmp_path / "m.onnx", opset=17)
    with pytest.raises(ValueError, match="multiples of 64; got 90 x 120"):
        export_network(model, size=(90, 120))
    with pytest.raises(ValueError, match="two positive ints"):
        export_onnx(model, tmp_path / "m.onnx", size=(0, 64))
    assert not (tmp_path / "m.onnx").exists()


def test_width_one_network(tmp_path):
    """The paper's DispNetC (width 1.0), once, at a small size."""
    model = realistic_model(width=1.0, seed=7)
    session = StereoSession(export_onnx(model, tmp_path / "w1.onnx"), threads=1)
    left, right = stereo_pair(96, 130, seed=8)
    assert np.abs(session.run(left, right) - predict(model, left, right)).max() < TOLERANCE_PX


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(),
                    reason=f"the shipped model {DEFAULT_CHECKPOINT} is not written yet (the "
                           "pretraining writes it); rerun once it exists")
def test_shipped_model_matches_pytorch(tmp_path):
    model = load_checkpoint()
    session = StereoSession(export_onnx(model, tmp_path / "shipped.onnx"), threads=1)
    for size in ((120, 150), (64, 64)):
        left, right = stereo_pair(*size, seed=9)
        assert np.abs(session.run(left, right) - predict(model, left, right)).max() < TOLERANCE_PX
