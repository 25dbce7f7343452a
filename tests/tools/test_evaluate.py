"""tools/evaluate.py: once as a user runs it (a subprocess: the interpreter start costs
seconds), then its ``main`` in-process through ``run_cli`` (same exit codes and messages)."""
import json
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from zole.checkpoint import save_checkpoint
from zole.cli import run_cli
from zole.data import SyntheticStereo, read_pfm, write_image, write_pfm
from zole.data.phone import PhoneGroundTruth
from zole.metrics import disparity_metrics
from zole.models import build_model

SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "evaluate.py"
TINY = ["--num-pairs", "2", "--image-size", "64", "96"]


@pytest.fixture(scope="module")
def main():
    return runpy.run_path(str(SCRIPT), run_name="evaluate")["main"]


def _run_in_process(main, argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, argv)
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err


def test_subprocess_on_two_phone_pairs_writes_every_metric(tiny_checkpoint, tmp_path):
    out, disparities = tmp_path / "out", tmp_path / "disp"
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--checkpoint", tiny_checkpoint, *TINY, "--threads", "1",
         "--output", str(out), "--save-disparity", str(disparities)],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert metrics["pairs"] == 2
    for key in ("psnr", "ssim", "epe", "3px", "d1"):
        assert isinstance(metrics[key], float) and np.isfinite(metrics[key]), key
    assert "3-px error" in (out / "metrics.md").read_text()
    assert "| PSNR | SSIM | EPE | 3-px error | D1 |" in result.stdout
    assert (out / "config.json").is_file() and (out / "command.sh").is_file()
    assert "evaluate" in result.stderr  # the tqdm progress bar
    # the PFMs are the predictions the metrics were computed on (hidden phone ground truth)
    names = sorted(path.name for path in disparities.iterdir())
    assert names == ["phone_test_000000.pfm", "phone_test_000001.pfm"]
    truth = PhoneGroundTruth("test", num_pairs=2, height=64, width=96)
    predicted = np.stack([read_pfm(disparities / name) for name in names])
    expected = disparity_metrics(predicted, np.stack([truth[0], truth[1]]))
    assert metrics["epe"] == pytest.approx(expected["epe"], rel=1e-5)
    assert metrics["3px"] == pytest.approx(expected["3px"], rel=1e-5)


def test_subprocess_user_error_is_one_line(tmp_path):
    missing = tmp_path / "absent.pt"
    result = subprocess.run([sys.executable, str(SCRIPT), "--checkpoint", str(missing), *TINY],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"error: {missing}: no such checkpoint file"]


@pytest.fixture(scope="module")
def folder_tree(tmp_path_factory):
    """ROOT/left, ROOT/right and ROOT/disp (PFM) of two synthetic 64 x 96 pairs."""
    root = tmp_path_factory.mktemp("pairs")
    for sub in ("left", "right", "disp"):
        (root / sub).mkdir()
    dataset = SyntheticStereo(2, 64, 96, max_disparity=16, seed=5, split="test",
                              num_objects=(6, 10))
    for index in range(2):
        sample = dataset[index]
        write_image(str(root / "left" / f"pair{index}.png"), sample["left"])
        write_image(str(root / "right" / f"pair{index}.png"), sample["right"])
        write_pfm(str(root / "disp" / f"pair{index}.pfm"), sample["disp"])
    return root, [dataset[index]["disp"] for index in range(2)]


def test_folder_tree_with_a_baseline(main, folder_tree, tmp_path, capsys):
    root, truth = folder_tree
    out = tmp_path / "out"
    code, stdout, _ = _run_in_process(main, [
        "--baseline", "ad-census", "--max-disparity", "16", "--dataset", "folder", "--root",
        str(root), "--output", str(out), "--save-disparity", str(tmp_path / "d"),
        "--no-progress"], capsys)
    assert code == 0
    report = json.loads((out / "metrics.json").read_text())
    assert report["model"] == "ad-census" and report["dataset"] == "folder"
    metrics = report["metrics"]
    assert set(metrics) == {"pairs", "psnr", "ssim", "epe", "3px", "d1"}
    constant = np.median(np.concatenate([t[np.isfinite(t)] for t in truth]))
    constant_epe = disparity_metrics(np.stack([np.full_like(t, constant) for t in truth]),
                                     np.stack(truth))["epe"]
    assert metrics["epe"] < 0.6 * constant_epe
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == ["pair0.pfm", "pair1.pfm"]
    assert "ad-census" in stdout


def test_folder_tree_with_a_checkpoint_at_a_resolution(main, folder_tree, tiny_checkpoint,
                                                        tmp_path, capsys):
    root, _ = folder_tree
    code, stdout, _ = _run_in_process(main, [
        "--checkpoint", tiny_checkpoint, "--dataset", "folder", "--root", str(root),
        "--resolution", "128x64", "--zoom", "1.5", "--output", str(tmp_path), "--no-progress"],
        capsys)
    assert code == 0
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["resolution"] == "128x64" and report["zoom"] == 1.5
    assert "at 128x64, r = 1.5" in report["model"] and "EPE" in stdout


@pytest.mark.parametrize("make_argv, message", [
    (lambda d, c: ["--checkpoint", str(d / "none.pt")], "no such checkpoint file"),
    (lambda d, c: ["--checkpoint", c, "--resolution", "1024by1024"], "is not WxH"),
    (lambda d, c: ["--checkpoint", c, "--resolution", "0x64"], "must be positive"),
    (lambda d, c: ["--baseline", "sgbm", "--dataset", "folder", "--root", str(d / "none")],
     "not found"),
    (lambda d, c: ["--baseline", "sgbm", "--dataset", "kitti2015"], "needs a root folder"),
    (lambda d, c: ["--baseline", "sgbm", "--checkpoint", c], "give one of"),
    (lambda d, c: ["--model", str(d / "none.onnx")], "ONNX model not found"),
])
def test_user_errors_end_in_one_line_and_exit_code_2(main, tiny_checkpoint, tmp_path, capsys,
                                                     make_argv, message):
    code, _, stderr = _run_in_process(main, make_argv(tmp_path, tiny_checkpoint) + TINY, capsys)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


@pytest.mark.parametrize("make_argv, message", [
    (lambda d, root: ["--output", str(d / "metrics.txt")],
     "--output {d}/metrics.txt is a file, not a folder"),
    (lambda d, root: ["--save-disparity", str(d / "metrics.txt" / "pfm")],
     "metrics.txt is a file"),
    (lambda d, root: ["--dataset", "folder", "--root", str(root), "--save-disparity",
                      str(root / "disp")], "--save-disparity {root}/disp is inside --root {root}"),
    (lambda d, root: ["--dataset", "folder", "--root", str(root), "--output", str(root)],
     "--output {root} is inside --root"),
    (lambda d, root: ["--num-pairs", "0"], "--num-pairs must be >= 1, got 0"),
])
def test_outputs_are_checked_before_the_evaluation(main, folder_tree, tmp_path, capsys,
                                                   monkeypatch, make_argv, message):
    """A bad --output or --save-disparity fails at once, not after the evaluation."""
    root, _ = folder_tree
    (tmp_path / "metrics.txt").write_text("keep")
    ground_truth = {path: path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}
    evaluated = []
    monkeypatch.setitem(main.__globals__, "evaluate", lambda *a, **k: evaluated.append(a))
    code, stdout, stderr = _run_in_process(main, ["--baseline", "sgbm", "--no-progress"]
                                           + make_argv(tmp_path, root), capsys)
    assert code == 2 and not evaluated
    lines = stderr.strip().splitlines()
    expected = message.format(d=tmp_path, root=root)
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], lines
    assert {path: path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()} \
        == ground_truth
    assert (tmp_path / "metrics.txt").read_text() == "keep"
