"""tools/convert_checkpoint.py: as a user runs it (a subprocess, twice: the interpreter start
costs seconds), and its ``main`` in-process for the other user errors."""
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from zole.caffe.caffemodel import encode_caffemodel
from zole.caffe.mapping import MEAN_LAYERS, caffe_net_from_state_dict
from zole.caffe.net import CaffeNet
from zole.checkpoint import read_checkpoint
from zole.models import build_model

SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "convert_checkpoint.py"


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True,
                          text=True, timeout=120)


def test_converts_a_caffemodel_to_pt(tmp_path):
    torch.manual_seed(0)
    model = build_model("DispNetS", width=0.125)
    layers = [(name, caffe_type) for name, caffe_type, _ in model.caffe_layers()]
    source = tmp_path / "DispNet_CVPR2016.caffemodel"
    source.write_bytes(encode_caffemodel(caffe_net_from_state_dict(model.state_dict(), layers)))
    result = _run(source, tmp_path / "dispnets.pt")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"wrote {tmp_path / 'dispnets.pt'}"
    contents = read_checkpoint(tmp_path / "dispnets.pt")
    assert contents["config"] == {"arch": "DispNetS", "width": 0.125}
    assert torch.equal(contents["state_dict"]["conv1.weight"], model.conv1.weight)


def _assert_one_error_line(stderr: str, message: str):
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("convert_checkpoint: error: "), lines
    assert message in lines[0]


def test_user_error_ends_in_one_line_and_exit_code_2(tmp_path):
    result = _run(tmp_path / "absent.caffemodel", tmp_path / "out.pt")
    assert result.returncode == 2
    _assert_one_error_line(result.stderr, f"{tmp_path / 'absent.caffemodel'}: no such Caffe "
                                          "model file")
    assert not (tmp_path / "out.pt").exists()


@pytest.fixture(scope="module")
def main():
    return runpy.run_path(str(SCRIPT), run_name="convert_checkpoint")["main"]


@pytest.mark.parametrize("make_args, message", [
    (lambda d: (d / "corrupt.caffemodel", d / "out.pt"), "not a valid binary Caffe model"),
    (lambda d: (d / "corrupt.caffemodel", d / "out.tflite"), "unknown checkpoint extension"),
    (lambda d: (d / "corrupt.pt", d / "out.h5"), "not a readable PyTorch checkpoint"),
    (lambda d: (d / "mismatch.caffemodel", d / "out.pt"), "conv2 blob 0 (weight): 1x1 in"),
    (lambda d: (d / "corrupt.caffemodel", d / "absent" / "out.pt"), "does not exist"),
], ids=["corrupt-caffemodel", "extension", "corrupt-pt", "mismatch", "no-directory"])
def test_other_user_errors(tmp_path, capsys, main, make_args, message):
    (tmp_path / "corrupt.caffemodel").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    (tmp_path / "corrupt.pt").write_bytes(b"PK\x03\x04" + bytes(64))
    model = build_model("DispNetC", width=0.125)
    layers = [(name, caffe_type) for name, caffe_type, _ in model.caffe_layers()]
    net = caffe_net_from_state_dict(model.state_dict(), layers, per_pixel_mean_hw=(1, 1))
    net.layer("conv2").blobs[0].data = torch.zeros(1, 1).numpy()
    (tmp_path / "mismatch.caffemodel").write_bytes(encode_caffemodel(net))
    assert main(list(map(str, make_args(tmp_path)))) == 2
    _assert_one_error_line(capsys.readouterr().err, message)
    assert not (tmp_path / "out.pt").exists()


def _small_net():
    torch.manual_seed(1)
    model = build_model("DispNetC", width=0.125)
    layers = [(name, caffe_type) for name, caffe_type, _ in model.caffe_layers()]
    return model, caffe_net_from_state_dict(model.state_dict(), layers, per_pixel_mean_hw=(1, 1))


def test_legacy_v1_net_needs_and_takes_mean(tmp_path, capsys, main):
    model, net = _small_net()
    legacy = CaffeNet(name="DispNetCorr1D", v1=True,
                      layers=[layer for layer in net.layers if layer.name not in MEAN_LAYERS])
    source = tmp_path / "legacy.caffemodel"
    source.write_bytes(encode_caffemodel(legacy))
    assert main([str(source), str(tmp_path / "out.pt")]) == 2
    _assert_one_error_line(capsys.readouterr().err, f"{source} has no DataAugmentation mean (a "
                                                    "legacy V1 net?); pass --mean B G R")
    assert main([str(source), str(tmp_path / "out.pt"), "--mean", "104", "117", "123"]) == 2
    _assert_one_error_line(capsys.readouterr().err, "outside 0..1")
    assert main([str(source), str(tmp_path / "out.pt"), "--mean", "0.25", "0.5", "0.75"]) == 0
    contents = read_checkpoint(tmp_path / "out.pt")
    assert contents["mean"] == contents["mean_right"] == [0.25, 0.5, 0.75]
    assert torch.equal(contents["state_dict"]["conv2.weight"], model.conv2.weight)


def test_non_finite_weights_end_in_one_line(tmp_path, capsys, main):
    _, net = _small_net()
    weight = net.layer("conv3_1").blobs[0].data.copy()
    weight.reshape(-1)[:12] = np.nan
    net.layer("conv3_1").blobs[0].data = weight
    (tmp_path / "nan.caffemodel").write_bytes(encode_caffemodel(net))
    assert main([str(tmp_path / "nan.caffemodel"), str(tmp_path / "out.pt")]) == 2
    _assert_one_error_line(capsys.readouterr().err, "conv3_1.weight contains 12 NaN/inf values")
    assert not (tmp_path / "out.pt").exists()


def test_help_lists_the_formats(capsys, main):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    help_text = capsys.readouterr().out
    for suffix in (".pt", ".caffemodel", ".caffemodel.h5", ".h5"):
        assert suffix in help_text
    assert "--mean B G R" in help_text
