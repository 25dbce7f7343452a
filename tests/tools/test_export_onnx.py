"""tools/export_onnx.py: exports, static shapes, and user errors in one line with exit code 2."""
import runpy
import sys
from pathlib import Path

import onnx
import pytest
import torch

import zole.checkpoint
from zole.checkpoint import DEFAULT_CHECKPOINT, save_checkpoint
from zole.cli import run_cli
from zole.models import build_model
from zole.onnx_runtime import StereoSession

TOOL = Path(__file__).resolve().parents[2] / "tools" / "export_onnx.py"


@pytest.fixture(scope="module")
def main():
    return runpy.run_path(str(TOOL), run_name="export_onnx")["main"]


@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "m.pt", build_model("DispNetC", width=0.125),
                           {"source": "cli test", "training": "none"})


def test_exports_deploy_raw_and_static(main, checkpoint, tmp_path, capsys):
    output = tmp_path / "new" / "d.onnx"  # the folder is made
    assert main(["--checkpoint", str(checkpoint), "--output", str(output)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {output}"
    assert StereoSession(output).config()["provenance"]["exported_from"] == "m.pt"
    assert main(["--checkpoint", str(checkpoint), "--output", str(tmp_path / "r.onnx"), "--raw",
                 "--opset", "17", "--height", "64", "--width", "128"]) == 0
    proto = onnx.load(str(tmp_path / "r.onnx"))
    dims = [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, 64, 128] and proto.opset_import[0].version == 17
    assert main(["--checkpoint", str(checkpoint), "--output", str(tmp_path / "s.onnx"),
                 "--height", "64", "--width", "70"]) == 0
    assert StereoSession(tmp_path / "s.onnx").input_shape == [1, 64, 70, 3]


def test_user_errors_in_process(main, checkpoint, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(zole.checkpoint, "DEFAULT_CHECKPOINT", tmp_path / "zole_dispnetc.pt")
    cases = [
        (["--output", str(tmp_path / "a.onnx")], "(the shipped model is written by the training"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.pt")],
         "must end in .onnx"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"), "--height", "64"],
         "give both --height and --width"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"), "--raw",
          "--height", "60", "--width", "64"], "multiples of 64; got 60 x 64"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--height", "50", "--width", "70"], "takes images of at least 64 px per side"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--quantize", "int8", "--calibration-pairs", "0"], "--calibration-pairs must be >= 1"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--calibration-dir", str(tmp_path)], "add --quantize int8"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--quantize", "int8", "--calibration-dir", str(tmp_path / "nowhere")],
         "no such folder"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--quantize", "int8", "--calibration-dir", str(tmp_path / "no_pairs")],
         "no stereo pairs found"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--float-layers", "conv1"], "--float-layers chooses what an int8 export keeps"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path / "a.onnx"),
          "--quantize", "int8", "--float-layers", "conv99"], "are not layers of this network"),
        (["--checkpoint", str(checkpoint), "--output", str(tmp_path)],
         f"--output {tmp_path} is a folder; give a file name"),
        (["--checkpoint", str(checkpoint), "--output", str(checkpoint / "a.onnx")],
         f"{checkpoint} is a file, not a folder"),
        (["--checkpoint", str(checkpoint), "--output", str(checkpoint)],
         f"--output {checkpoint} is --checkpoint {checkpoint}: the output would overwrite"),
    ]
    for side in ("left", "right"):
        (tmp_path / "no_pairs" / side).mkdir(parents=True)
    before = checkpoint.read_bytes()
    for argv, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            run_cli(main, argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not (tmp_path / "a.onnx").exists() and checkpoint.read_bytes() == before


def test_script_entry_point(tmp_path, capsys, monkeypatch):
    """``python tools/export_onnx.py ...``: the __main__ wiring, run in this interpreter (a new
    one would spend seconds importing torch)."""
    monkeypatch.setattr(sys, "argv", [str(TOOL), "--checkpoint", str(tmp_path / "x.pt"),
                                      "--output", str(tmp_path / "x.onnx")])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(TOOL), run_name="__main__")
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip() == f"error: checkpoint not found: {tmp_path / 'x.pt'}"


def test_help_names_the_default_checkpoint(main, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    assert DEFAULT_CHECKPOINT.name in capsys.readouterr().out
