"""tools/infer_onnx.py as a user runs it: in a subprocess where torch, onnx and the other
modules of the ``train`` extra cannot be imported (the runtime-only install, ``pip install
zole``), on an OpenCV without ``cv2.setLogLevel`` (4.13 and later)."""
import hashlib
import runpy
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from zole.io import read_kitti_disparity, read_pfm
from zole.models import build_model
from zole.onnx.export import export_onnx
from zole.onnx_runtime import StereoSession

from zole.cli import run_cli

TOOL = Path(__file__).resolve().parents[2] / "tools" / "infer_onnx.py"
# OpenCV 4.13+: cv2.setLogLevel is gone, cv2.utils.logging.setLogLevel does the job.
_NEW_OPENCV = ("import runpy, sys, types, cv2; set_level = cv2.setLogLevel; del cv2.setLogLevel; "
               "cv2.utils.logging = types.SimpleNamespace(setLogLevel=set_level, "
               "LOG_LEVEL_SILENT=0); sys.argv = sys.argv[1:]; "
               "runpy.run_path(sys.argv[0], run_name='__main__')")


def _run(env, *args):
    return subprocess.run([sys.executable, "-c", _NEW_OPENCV, str(TOOL), *map(str, args)],
                          capture_output=True, text=True, timeout=180, env=env)


def _digest(*folders):
    return {path: hashlib.sha256(path.read_bytes()).hexdigest()
            for folder in folders for path in sorted(Path(folder).rglob("*")) if path.is_file()}


def test_the_environment_has_no_torch(no_training_extra):
    result = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True,
                            timeout=60, env=no_training_extra)
    assert result.returncode == 1 and "No module named 'torch'" in result.stderr


def _pair(seed, height=64, width=96):
    rng = np.random.default_rng(seed)
    left = cv2.resize(rng.integers(0, 256, (height // 3, width // 3, 3), dtype=np.uint8),
                      (width, height))
    return left, np.ascontiguousarray(np.roll(left, -3, axis=1))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    folder = tmp_path_factory.mktemp("infer")
    torch.manual_seed(0)
    model = build_model("DispNetC", width=0.125).eval()
    with torch.no_grad():
        model.Convolution11.weight.mul_(40.0)
    deploy = export_onnx(model, folder / "deploy.onnx")
    raw = export_onnx(model, folder / "raw.onnx", raw=True)
    pairs = folder / "pairs"
    pairs.mkdir()
    for index in range(2):
        left, right = _pair(index)
        cv2.imwrite(str(pairs / f"scene{index}_L.png"), left)
        cv2.imwrite(str(pairs / f"scene{index}_R.png"), right)
    return folder, deploy, raw, StereoSession(deploy, threads=1)


@pytest.fixture(scope="module")
def main():
    return runpy.run_path(str(TOOL), run_name="infer_onnx")["main"]


def _in_process(main, capsys, *args):
    """(exit code, stderr lines) of the tool's main through run_cli, as __main__ runs it."""
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, [str(a) for a in args])
    return exit_info.value.code, capsys.readouterr().err.strip().splitlines()


def test_one_pair_to_kitti_png_and_picture(setup, tmp_path, no_training_extra):
    folder, deploy, _, session = setup
    result = _run(no_training_extra, "--model", deploy,
                  "--left", folder / "pairs" / "scene0_L.png",
                  "--right", folder / "pairs" / "scene0_R.png",
                  "--output", tmp_path / "new" / "d.png",  # the folder is made
                  "--colorize", tmp_path / "d_vis.png", "--threads", 1)
    assert result.returncode == 0, result.stderr
    assert "1 pair(s), median latency" in result.stdout
    expected = session.predict(*_pair(0))
    assert np.abs(read_kitti_disparity(tmp_path / "new" / "d.png")
                  - np.clip(expected, 1 / 256, None)).max() <= 0.5 / 256 + 1e-6
    assert cv2.imread(str(tmp_path / "d_vis.png")).shape == (64, 96, 3)


def test_folder_of_pairs_with_zoom(setup, tmp_path, no_training_extra):
    """Disparity and pictures in one folder (the Makefile's demo): .pfm and .png differ."""
    folder, deploy, _, session = setup
    before = _digest(folder / "pairs")
    result = _run(no_training_extra, "--model", deploy, "--pairs-dir", folder / "pairs",
                  "--output-dir", tmp_path / "out", "--colorize-dir", tmp_path / "out",
                  "--format", "pfm", "--zoom", 1.5, "--threads", 1)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[-1].startswith("2 pair(s), median latency") and "zoom 1.5" in lines[-1]
    assert sum(line.startswith("scene") and " ms -> " in line for line in lines) == 2
    for index in range(2):
        expected = session.predict(*_pair(index), zoom=1.5)
        np.testing.assert_allclose(read_pfm(tmp_path / "out" / f"scene{index}.pfm"), expected,
                                   rtol=1e-5, atol=1e-5)
        assert cv2.imread(str(tmp_path / "out" / f"scene{index}.png")).shape == (64, 96, 3)
    assert _digest(folder / "pairs") == before


def test_a_user_error_in_a_new_interpreter_is_one_line(setup, tmp_path, no_training_extra):
    """OpenCV's own decoder log is silenced (through cv2.utils.logging): one line on stderr."""
    folder, deploy, _, _ = setup
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(20))
    result = _run(no_training_extra, "--model", deploy,
                  "--left", folder / "pairs" / "scene0_L.png", "--right", broken,
                  "--output", tmp_path / "d.pfm")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {broken}: OpenCV cannot read this file as an image"]
    assert not (tmp_path / "d.pfm").exists()


@pytest.mark.parametrize("case, message", [
    ("junk-model", "junk.onnx: not a loadable ONNX model"),
    ("raw-model", "bare-network (--raw) export"),
    ("size-mismatch", "stereo pair size mismatch"),
    ("mixed-modes", "give either --left, --right and --output"),
    ("tiny-images", "tiny_L.png: the images are 8x8 (W x H); DispNetC needs at least 64 px"),
    ("tiny-after-zoom", "scene0_L.png: the images zoomed by 0.5 are 48x32"),
    ("zoom", "--zoom must be a positive number, got 0"),
    ("threads", "--threads must be >= 1, got 0"),
    ("output-is-a-folder", "is a folder; give a file name"),
    ("output-under-a-file", "notes.txt is a file, not a folder"),
    ("output-extension", "--output {tmp}/d.tif: unknown extension"),
    ("output-is-left", "--output {left} is --left {left}: the output would overwrite the input"),
    ("output-is-a-link-to-left", "is --left {left}: the output would overwrite"),
    ("colorize-is-right", "--colorize {right} is --right {right}"),
    ("colorize-is-output", "--output and --colorize both write {tmp}/d.png"),
])
def test_one_pair_user_errors(setup, main, capsys, tmp_path, case, message):
    folder, deploy, raw, _ = setup
    left, right = folder / "pairs" / "scene0_L.png", folder / "pairs" / "scene0_R.png"
    model, output, extra = deploy, tmp_path / "d.pfm", []
    if case == "junk-model":
        model = tmp_path / "junk.onnx"
        model.write_bytes(b"\x00" * 64)
    elif case == "raw-model":
        model = raw
    elif case == "size-mismatch":
        right = tmp_path / "small.png"
        cv2.imwrite(str(right), np.zeros((40, 72, 3), np.uint8))
    elif case == "mixed-modes":
        extra = ["--output-dir", tmp_path]
    elif case == "tiny-images":
        left, right = tmp_path / "tiny_L.png", tmp_path / "tiny_R.png"
        for path in (left, right):
            cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))
    elif case == "tiny-after-zoom":
        extra = ["--zoom", 0.5]
    elif case == "zoom":
        extra = ["--zoom", 0]
    elif case == "threads":
        extra = ["--threads", 0]
    elif case == "output-is-a-folder":
        output = tmp_path
    elif case == "output-under-a-file":
        (tmp_path / "notes.txt").write_text("keep")
        output = tmp_path / "notes.txt" / "d.pfm"
    elif case == "output-extension":
        output = tmp_path / "d.tif"
    elif case == "output-is-left":
        output = left
    elif case == "output-is-a-link-to-left":
        output = tmp_path / "link.png"
        output.symlink_to(left)
    elif case == "colorize-is-right":
        extra = ["--colorize", right]
    elif case == "colorize-is-output":
        output = tmp_path / "d.png"
        extra = ["--colorize", output]
    before = _digest(folder, tmp_path)
    code, lines = _in_process(main, capsys, "--model", model, "--left", left, "--right", right,
                              "--output", output, *extra)
    assert code == 2
    expected = message.format(tmp=tmp_path, left=left, right=right)
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert _digest(folder, tmp_path) == before  # nothing written, no input touched


@pytest.fixture
def views(tmp_path):
    """L/ and R/ with one pair each; the outputs' folder OUT/ does not exist yet."""
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        for index, view in enumerate(_pair(0)):
            if "LR"[index] == side:
                cv2.imwrite(str(tmp_path / side / "a.png"), view)
    return tmp_path


@pytest.mark.parametrize("case, message", [
    ("output-dir-is-left-dir", "--output-dir {tmp}/L is an input folder {tmp}/L: outputs must "
                               "not go into a folder of input images"),
    ("output-dir-is-left-dir-pfm", "--output-dir {tmp}/L is an input folder"),
    ("colorize-dir-is-right-dir", "--colorize-dir {tmp}/R is an input folder {tmp}/R"),
    ("output-dir-links-to-left-dir", "--output-dir {tmp}/link is an input folder {tmp}/L"),
    ("png-and-pictures-in-one-folder", "--output-dir and --colorize-dir both write "
                                       "{tmp}/OUT/a.png"),
    ("two-images-one-name", "{tmp}/L: a.PNG and a.png have the same name 'a'"),
    ("output-dir-is-a-file", "--output-dir {tmp}/L/a.png is a file, not a folder"),
])
def test_folder_user_errors(setup, main, capsys, views, case, message):
    _, deploy, _, _ = setup
    tmp = views
    output_dir, extra = tmp / "OUT", ["--format", "png"]
    if case == "output-dir-is-left-dir":
        output_dir = tmp / "L"
    elif case == "output-dir-is-left-dir-pfm":
        output_dir, extra = tmp / "L", ["--format", "pfm"]
    elif case == "colorize-dir-is-right-dir":
        extra = ["--format", "pfm", "--colorize-dir", tmp / "R"]
    elif case == "output-dir-links-to-left-dir":
        output_dir = tmp / "link"
        output_dir.symlink_to(tmp / "L", target_is_directory=True)
    elif case == "png-and-pictures-in-one-folder":
        extra = ["--format", "png", "--colorize-dir", output_dir]
    elif case == "two-images-one-name":
        (tmp / "L" / "a.PNG").write_bytes((tmp / "L" / "a.png").read_bytes())
    elif case == "output-dir-is-a-file":
        output_dir = tmp / "L" / "a.png"
    before = _digest(tmp)
    code, lines = _in_process(main, capsys, "--model", deploy, "--left-dir", tmp / "L",
                              "--right-dir", tmp / "R", "--output-dir", output_dir, *extra)
    assert code == 2
    expected = message.format(tmp=tmp)
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert _digest(tmp) == before and not (tmp / "OUT").exists()


def test_int8_model_warns_on_pairs_wider_than_its_calibration(setup, main, capsys, tmp_path):
    """An int8 model records the size of its calibration pairs; on pairs much wider than those
    (larger disparities than its ranges cover) the tool warns once and still runs."""
    from zole.onnx.quantize import quantize_int8

    folder, _, _, _ = setup
    torch.manual_seed(0)
    model = build_model("DispNetC", width=0.125).eval()
    folded = export_onnx(model, tmp_path / "folded.onnx", fold_weights=True)
    int8 = quantize_int8(folded, tmp_path / "int8.onnx", calibration_pairs=1, height=64,
                         width=96)
    assert StereoSession(int8).calibration_size == (64, 96)
    assert StereoSession(folder / "deploy.onnx").calibration_size is None
    for width, warned in ((96, False), (192, True)):
        pairs = tmp_path / f"pairs{width}"
        pairs.mkdir()
        for index in range(2):
            left, right = _pair(index, width=width)
            cv2.imwrite(str(pairs / f"s{index}_L.png"), left)
            cv2.imwrite(str(pairs / f"s{index}_R.png"), right)
        code, err = _in_process(main, capsys, "--model", int8, "--pairs-dir", pairs,
                                "--output-dir", tmp_path / f"out{width}")
        assert code == 0 and len(list((tmp_path / f"out{width}").glob("*.pfm"))) == 2
        warnings = [line for line in err if line.startswith("warning: ")]
        assert len(warnings) == (1 if warned else 0), err
        if warned:
            assert "calibrated on pairs 96 px wide; 192 px wide" in warnings[0]
