"""zole.onnx.export: the deploy pipeline in onnxruntime against zole.inference.predict, at sizes
other than the traced one (and not multiples of 64), each image normalised with its own mean,
the graph it writes and its metadata, and the refusal of weights that are not finite."""
import json
import runpy
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from zole.checkpoint import (DEFAULT_CHECKPOINT, NonFiniteWeightsError, export_checkpoint,
                             load_checkpoint, save_checkpoint)
from zole.cli import run_cli
from zole.inference import adapted_size, predict, predict_tensor, resample
from zole.models import build_model
from zole.onnx.export import META_MEAN_RIGHT, TRACE_SIZE, export_network, export_onnx
from zole.onnx.pipeline import RESIZE_ATTRIBUTES
from zole.onnx_runtime import (DEPLOY_INPUTS, DEPLOY_OUTPUT, GRAPH_DEPLOY, GRAPH_RAW, META_ARCH,
                               META_GRAPH, META_MEAN, META_PROVENANCE, META_WIDTH, RAW_INPUTS,
                               StereoSession)
from zole.zoom import rescaled

TOLERANCE_PX = 1e-3  # max |onnxruntime - PyTorch| disparity
EXPORT_TOOL = Path(__file__).resolve().parents[2] / "tools" / "export_onnx.py"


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
    # predict_tensor: the pipeline at any size (predict refuses pairs under 64 px per side)
    expected = predict_tensor(model, *(torch.from_numpy(image).permute(2, 0, 1)[None].float()
                                       for image in (left, right)))[0, 0].numpy()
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
    assert json.loads(props[META_MEAN]) == model.mean[0].reshape(-1).tolist()
    assert json.loads(props[META_MEAN_RIGHT]) == model.mean[1].reshape(-1).tolist()
    assert json.loads(props[META_PROVENANCE]) == {"source": "test", "training": "none"}


def _deploy_with_views(model, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """zole.inference's deploy computation, each image preprocessed with its own mean."""
    height, width = left.shape[:2]
    adapted = adapted_size(height, width)
    views = [resample(model.preprocess(torch.from_numpy(image).permute(2, 0, 1)[None].float(),
                                       view), adapted)
             for image, view in ((left, "left"), (right, "right"))]
    with torch.no_grad():
        flow = model(*views)
    return (resample(flow, (height, width)) * (-(width / adapted[1])))[0, 0].numpy()


def test_each_image_is_normalised_with_its_own_mean(tmp_path):
    model = realistic_model(width=0.125, seed=10)
    with torch.no_grad():
        model.mean[1] = torch.tensor([0.30, 0.52, 0.39]).reshape(3, 1, 1)  # left: .41 .45 .48
    session = StereoSession(export_onnx(model, tmp_path / "two_means.onnx"), threads=1)
    left, right = stereo_pair(70, 100, seed=11)
    expected = _deploy_with_views(model, left, right)
    got = session.run(left, right)
    assert np.abs(got - expected).max() < TOLERANCE_PX
    # The means matter: swapping them, or one mean for both, changes the result.
    with torch.no_grad():
        model.mean.copy_(model.mean.flip(0))
    assert np.abs(got - _deploy_with_views(model, left, right)).max() > 100 * TOLERANCE_PX


def test_non_finite_weights_are_not_exported(tmp_path, capsys):
    model = build_model("DispNetC", width=0.125)
    with torch.no_grad():
        model.conv3_1.weight.view(-1)[:12] = float("nan")
    with pytest.raises(NonFiniteWeightsError, match="conv3_1.weight contains 12 NaN/inf values"):
        export_onnx(model, tmp_path / "nan.onnx")
    checkpoint = save_checkpoint(tmp_path / "nan.pt", model)
    with pytest.raises(NonFiniteWeightsError, match="conv3_1.weight contains 12 NaN/inf values"):
        export_checkpoint(tmp_path / "nan.onnx", checkpoint)
    # tools/export_onnx.py: one line, exit code 2
    main = runpy.run_path(str(EXPORT_TOOL), run_name="export_onnx")["main"]
    with pytest.raises(SystemExit) as info:
        run_cli(main, ["--checkpoint", str(checkpoint), "--output", str(tmp_path / "nan.onnx")])
    assert info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "conv3_1.weight contains 12 NaN/inf values" in lines[0], lines
    assert not (tmp_path / "nan.onnx").exists()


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


@pytest.fixture(scope="module", params=["random", "shipped"])
def zoom_models(request, tmp_path_factory):
    """A small random DispNetC (peak 10 px: well conditioned at 500 x 741) and the shipped one."""
    if request.param == "shipped":
        if not DEFAULT_CHECKPOINT.is_file():
            pytest.skip(f"the shipped model {DEFAULT_CHECKPOINT} is not written yet")
        model = load_checkpoint()
    else:
        model = realistic_model(width=0.125, seed=11, peak=10.0)
    path = export_onnx(model, tmp_path_factory.mktemp("zoom") / f"{request.param}.onnx")
    return model, StereoSession(path, threads=1)


@pytest.mark.parametrize("zoom", [1.5, 2.0])
def test_zoom_matches_pytorch_on_a_phone_sized_pair(zoom_models, zoom, torch_generic_kernels):
    """Eq. (1) in onnxruntime (StereoSession.predict, tools/infer_onnx.py --zoom) and in PyTorch
    (zole.zoom.rescaled of predict_tensor), on a 500 x 741 pair. The graph takes uint8 images,
    so PyTorch's network gets the zoomed pair rounded as well; fed unrounded, its disparity
    differs by the rounding's effect (about 0.015 px for the shipped model), not by the zoom."""
    model, session = zoom_models
    left, right = stereo_pair(500, 741, seed=3)

    def uint8_network(left, right):
        return predict_tensor(model, left.clamp(0, 255).round(), right.clamp(0, 255).round())

    expected = rescaled(uint8_network, zoom)(
        *(torch.from_numpy(view).permute(2, 0, 1)[None].float() for view in (left, right)))
    got = session.predict(left, right, zoom=zoom)
    assert got.shape == (500, 741)
    assert np.abs(expected).max() > 3.0  # non-trivial disparities
    assert np.abs(got - expected[0, 0].numpy()).max() < TOLERANCE_PX
