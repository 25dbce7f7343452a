"""zole.experiments.scale_diversity and tools/scale_diversity.py: scales, ``zole.zoom.rescaled`` around a
predictor against the network's own zoom/resolution path, and the sweep with its table and
strip."""
import json
import runpy
from pathlib import Path

import pytest
import torch

from zole.checkpoint import save_checkpoint
from zole.cli import run_cli
from zole.evaluation import model_predictor
from zole.inference import predict_tensor
from zole.models import build_model
from zole.experiments.scale_diversity import DEFAULT_ZOOMS, Scale, parse_resolution, scales_of
from zole.zoom import rescaled

SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "scale_diversity.py"


@pytest.mark.parametrize("text, expected", [("1280x384", (384, 1280)), ("1024X1024", (1024, 1024)),
                                            ("896", (896, 896)), (" 64 x 32 ", (32, 64))])
def test_parse_resolution_gives_height_width(text, expected):
    assert parse_resolution(text) == expected


@pytest.mark.parametrize("text", ["", "x384", "1280x", "12.5x4", "-3x4", "0x10", "axb"])
def test_parse_resolution_refuses_bad_strings(text):
    with pytest.raises(ValueError, match="resolution"):
        parse_resolution(text)


def test_scales_of_and_labels():
    assert [s.zoom for s in scales_of()] == list(DEFAULT_ZOOMS)
    scales = scales_of(["896x256"], [1, 1.5])
    assert [s.label for s in scales] == ["896x256", "r = 1", "r = 1.5"]
    assert scales[0] == Scale(1.0, (256, 896))
    with pytest.raises(ValueError, match="zoom"):
        scales_of(zooms=[0])


def _constant(value):
    """A predictor of ``value`` px at every pixel, whatever the size it is fed at."""
    def predict(left, right):
        return torch.full((left.shape[0], 1, *left.shape[-2:]), float(value))
    return predict


def test_rescaled_scales_the_disparity_back():
    left = right = torch.rand(2, 3, 20, 30) * 255
    assert torch.allclose(rescaled(_constant(6.0), zoom=2.0)(left, right),
                          torch.full((2, 1, 20, 30), 3.0))
    at_resolution = rescaled(_constant(6.0), resolution=(40, 90))(left, right)
    assert at_resolution.shape == (2, 1, 20, 30)
    assert torch.allclose(at_resolution, torch.full_like(at_resolution, 6.0 * 30 / 90))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    torch.manual_seed(0)
    model = build_model("DispNetC", 0.125).eval()
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, model, {"source": "test", "training": "random init"})
    return model, str(path)


def test_rescaled_matches_the_network_path(tiny):
    """Wrapping the plain network gives model_predictor's zoom and resolution exactly."""
    model, _ = tiny
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, 64, 96, generator=generator) * 255 for _ in range(2))
    plain = lambda l, r: predict_tensor(model, l, r)  # noqa: E731
    for zoom, resolution in ((1.5, None), (1.0, (64, 128)), (1.25, (96, 128))):
        wrapped = rescaled(plain, zoom, resolution)(left, right)
        direct = model_predictor(model, zoom, resolution)(left, right)
        assert torch.equal(wrapped, direct), (zoom, resolution)  # one operator, one result
    assert not torch.allclose(rescaled(plain, 2.0)(left, right), plain(left, right))


def test_tool_sweeps_resolutions_and_zooms_and_draws_the_strip(tiny, tmp_path, capsys):
    _, checkpoint = tiny
    main = runpy.run_path(str(SCRIPT), run_name="scale_diversity")["main"]
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, ["--checkpoint", checkpoint, "--num-pairs", "2", "--image-size", "64", "96",
                       "--resolutions", "128x64", "--zooms", "1", "1.5", "--output",
                       str(tmp_path), "--no-progress", "--pair-index", "1"])
    assert exit_info.value.code == 0
    report = json.loads((tmp_path / "scale_diversity.json").read_text())
    assert [row["label"] for row in report["scales"]] == ["128x64", "r = 1", "r = 1.5"]
    for row in report["scales"]:
        assert set(row["metrics"]) >= {"3px", "epe", "psnr", "ssim"}
        assert 0.0 <= row["metrics"]["3px"] <= 1.0
    epes = [row["metrics"]["epe"] for row in report["scales"]]
    assert len(set(epes)) == 3  # each scale is a different input
    table = (tmp_path / "scale_diversity.md").read_text()
    assert all(f"| {label} |" in table for label in ("128x64", "r = 1", "r = 1.5"))
    png = tmp_path / "scale_diversity.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "config.json").is_file()
    assert "3-px error" in capsys.readouterr().out


def test_tool_refuses_a_dataset_without_ground_truth(tiny, tmp_path, capsys):
    main = runpy.run_path(str(SCRIPT), run_name="scale_diversity")["main"]
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, ["--checkpoint", tiny[1], "--dataset", "kitti-object", "--root",
                       str(tmp_path), "--output", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "no ground truth" in capsys.readouterr().err
