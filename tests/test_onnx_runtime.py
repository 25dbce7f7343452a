"""zole.onnx_runtime: the torch-free session, pairing of folders and the disparity writers
(read back with zole.io's readers)."""
import re
import subprocess
import sys
import types

import cv2
import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

import zole.io
from zole.baselines import pairwise_predictor
from zole.cli import UserError
from zole.io import KITTI_DISPARITY_SCALE, MIN_INPUT_SIZE, read_kitti_disparity, read_pfm
from zole.models import build_model
from zole.onnx.export import export_onnx
from zole.onnx_runtime import OnnxModelError, StereoSession, find_pairs, write_disparity
from zole.zoom import rescaled, resample


@pytest.fixture(scope="module")
def deploy_model(tmp_path_factory):
    torch.manual_seed(0)
    model = build_model("DispNetC", width=0.125).eval()
    with torch.no_grad():
        model.Convolution11.weight.mul_(40.0)
    return export_onnx(model, tmp_path_factory.mktemp("runtime") / "deploy.onnx")


def test_imports_without_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import zole.onnx_runtime, zole.cli\n"
            "assert sys.modules['torch'] is None\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'zole'))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ("['zole', 'zole.cli', 'zole.io', 'zole.onnx_runtime', "
                                     "'zole.zoom']")


def test_writers_read_back_with_zole_io(tmp_path):
    rng = np.random.default_rng(0)
    disp = (rng.random((7, 9)) * 80).astype(np.float32)
    disp[0, 0] = -0.3   # a network can predict slightly negative disparity
    write_disparity(tmp_path / "d.pfm", disp)
    assert np.array_equal(read_pfm(tmp_path / "d.pfm"), disp)
    write_disparity(tmp_path / "d.png", disp)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    back = read_kitti_disparity(tmp_path / "d.png")
    assert np.abs(back[1:] - disp[1:]).max() <= 0.5 / KITTI_DISPARITY_SCALE
    assert back[0, 0] == 1 / KITTI_DISPARITY_SCALE  # clipped to the smallest valid value
    write_disparity(tmp_path / "d.npy", disp)
    assert np.array_equal(np.load(tmp_path / "d.npy"), disp)
    disp[2, 3] = np.nan
    with pytest.raises(ValueError, match="unknown disparity format '.tif'"):
        write_disparity(tmp_path / "d.tif", disp)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_disparity(tmp_path / "absent" / "d.pfm", disp)
    with pytest.raises(ValueError, match="NaN or inf"):
        write_disparity(tmp_path / "n.png", disp)


def _touch_images(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:  # the pairing reads names only
        (folder / name).write_bytes(b"")


def test_find_pairs(tmp_path):
    _touch_images(tmp_path / "a" / "left", ["x.png", "y.jpg"])
    _touch_images(tmp_path / "a" / "right", ["x.png", "y.png"])
    assert [p[0] for p in find_pairs(pairs_dir=tmp_path / "a")] == ["x", "y"]
    assert find_pairs(tmp_path / "a" / "left", tmp_path / "a" / "right")[1][1].name == "y.jpg"
    _touch_images(tmp_path / "b", ["s1_L.png", "s1_R.png", "s2_l.png", "s2_r.png", "notes.txt"])
    pairs = find_pairs(pairs_dir=tmp_path / "b")
    assert [(n, l.name, r.name) for n, l, r in pairs] == [("s1", "s1_L.png", "s1_R.png"),
                                                          ("s2", "s2_l.png", "s2_r.png")]
    _touch_images(tmp_path / "c", ["s1_L.png"])
    with pytest.raises(ValueError, match="1 image.* without their other view: s1"):
        find_pairs(pairs_dir=tmp_path / "c")
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match="no stereo pairs found"):
        find_pairs(pairs_dir=tmp_path / "d")
    with pytest.raises(FileNotFoundError, match="image folder not found"):
        find_pairs(tmp_path / "absent", tmp_path / "a" / "right")


def _batch(image):
    return image.transpose(2, 0, 1)[None].astype(np.float32)


def test_zoom_is_resample_run_resample_back(deploy_model):
    """Eq. (1) in the runtime: both views resampled by r (antialiased bilinear, zole.zoom) and
    rounded to the graph's uint8, run, the disparity resampled back and divided by r."""
    session = StereoSession(deploy_model, threads=1)
    rng = np.random.default_rng(1)
    left = cv2.resize(rng.integers(0, 256, (22, 32, 3), dtype=np.uint8), (96, 66))
    right = np.ascontiguousarray(np.roll(left, -3, axis=1))
    zoomed = [np.rint(resample(_batch(view), (99, 144)))[0].transpose(1, 2, 0).astype(np.uint8)
              for view in (left, right)]
    expected = resample(session.run(*zoomed)[None, None], (66, 96))[0, 0] / 1.5
    got = session.predict(left, right, zoom=1.5)
    assert got.shape == (66, 96) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    assert not np.allclose(got, session.predict(left, right))
    # shrinking (r < 1, and the disparity back at r > 1) is antialiased, unlike cv2's LINEAR
    fine = session.run(*zoomed)
    cv2_back = cv2.resize(fine, (96, 66), interpolation=cv2.INTER_LINEAR) / 1.5
    assert np.abs(got - cv2_back).max() > 1e-3
    with pytest.raises(ValueError, match="zoom must be a positive finite number"):
        session.predict(left, right, zoom=0)
    with pytest.raises(ValueError, match="resolution must be two positive ints"):
        session.predictor(resolution=(0, 64))
    with pytest.raises(UserError, match=re.escape("the images at 60x50 are 60x50")):
        session.predict(left, right, resolution=(50, 60))


@pytest.mark.parametrize("zoom, resolution", [(1.5, None), (2.0, None), (0.75, None),
                                              (1.0, (80, 130)), (1.25, (70, 100))])
def test_runtime_zoom_is_the_pytorch_operator(deploy_model, torch_generic_kernels, zoom,
                                              resolution):
    """tools/infer_onnx.py --zoom (numpy resampling) and zole.zoom.rescaled of the same graph
    with PyTorch's resampling, as tools/evaluate.py ran ONNX models: the same disparity."""
    session = StereoSession(deploy_model, threads=1)
    left, right = (cv2.resize(np.random.default_rng(seed).integers(0, 256, (30, 40, 3),
                                                                   dtype=np.uint8), (150, 100))
                   for seed in (2, 3))
    with_torch = rescaled(pairwise_predictor(session.run), zoom, resolution)(
        *(torch.from_numpy(_batch(view)) for view in (left, right)))[0, 0].numpy()
    got = session.predict(left, right, zoom=zoom, resolution=resolution)
    assert got.shape == (100, 150)
    np.testing.assert_array_equal(got, with_torch)


def test_session_refuses_bad_models_and_inputs(tmp_path, deploy_model):
    (tmp_path / "junk.onnx").write_bytes(b"this is not an ONNX model")
    with pytest.raises(OnnxModelError, match="junk.onnx: not a loadable ONNX model"):
        StereoSession(tmp_path / "junk.onnx")
    with pytest.raises(FileNotFoundError, match="ONNX model not found"):
        StereoSession(tmp_path / "absent.onnx")
    identity = helper.make_model(helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "other",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])]),
        opset_imports=[helper.make_opsetid("", 18)])
    identity.ir_version = 9
    onnx.save(identity, str(tmp_path / "other.onnx"))
    with pytest.raises(OnnxModelError, match=r"has inputs \['x'\] and outputs \['y'\]; a zole "
                                             "deploy model has inputs left, right"):
        StereoSession(tmp_path / "other.onnx")
    session = StereoSession(deploy_model, threads=1)
    image = np.zeros((64, 80, 3), np.uint8)
    with pytest.raises(ValueError, match=r"left 80x64 and right 81x64 \(W x H\)"):
        session.run(image, np.zeros((64, 81, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8 H x W x 3 BGR image.*float32"):
        session.run(image.astype(np.float32), image)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        StereoSession(deploy_model, threads=0)


@pytest.mark.parametrize("size, zoom, message", [
    ((1, 1), 1.0, "the images are 1x1 (W x H); DispNetC needs at least 64 px per side"),
    ((8, 8), 1.0, "the images are 8x8"),
    ((63, 200), 1.0, "the images are 200x63"),
    ((8, 8), 8.0, "the images are 8x8"),  # zooming a tiny pair up does not make it usable
    ((100, 120), 0.5, "the images zoomed by 0.5 are 60x50"),
])
def test_predict_refuses_images_below_the_minimum(deploy_model, size, zoom, message):
    session = StereoSession(deploy_model, threads=1)
    image = np.zeros((*size, 3), np.uint8)
    with pytest.raises(UserError, match=re.escape(message)):
        session.predict(image, image, zoom=zoom)
    smallest = np.zeros((MIN_INPUT_SIZE, MIN_INPUT_SIZE, 3), np.uint8)
    assert session.predict(smallest, smallest).shape == (MIN_INPUT_SIZE, MIN_INPUT_SIZE)
    assert session.run(image, image).shape == size  # the bare graph takes any size


def test_find_pairs_refuses_two_images_with_one_name(tmp_path):
    _touch_images(tmp_path / "left", ["a.png", "a.PNG", "b.png"])
    _touch_images(tmp_path / "right", ["a.png", "b.png"])
    with pytest.raises(UserError, match="a.PNG and a.png have the same name 'a'"):
        find_pairs(tmp_path / "left", tmp_path / "right")
    _touch_images(tmp_path / "pairs", ["s_L.png", "s_l.jpg", "s_R.png"])
    with pytest.raises(UserError, match="s_L.png and s_l.jpg have the same name 's'"):
        find_pairs(pairs_dir=tmp_path / "pairs")
    (tmp_path / "file.png").write_bytes(b"")
    with pytest.raises(UserError, match="file.png is a file, not an image folder"):
        find_pairs(tmp_path / "file.png", tmp_path / "right")


class _Recorder:
    def __init__(self):
        self.levels = []

    def setLogLevel(self, level):  # noqa: N802 (OpenCV's name)
        self.levels.append(level)


@pytest.mark.parametrize("layout", ["utils.logging", "cv2.setLogLevel", "neither"])
def test_quiet_opencv_logging_works_on_every_opencv(monkeypatch, layout):
    """OpenCV up to 4.12 has cv2.setLogLevel, later ones cv2.utils.logging.setLogLevel only;
    tools/infer_onnx.py crashed on the latter."""
    fake_cv2 = types.SimpleNamespace(utils=types.SimpleNamespace())
    recorder = _Recorder()
    if layout == "utils.logging":
        recorder.LOG_LEVEL_SILENT = 0
        fake_cv2.utils.logging = recorder
    elif layout == "cv2.setLogLevel":
        fake_cv2.setLogLevel = recorder.setLogLevel
    monkeypatch.setattr(zole.io, "cv2", fake_cv2)
    zole.io.quiet_opencv_logging()
    assert recorder.levels == ([] if layout == "neither" else [0])
