"""Supervised pretraining: the Caffe six-scale loss and a seconds-long run of the tool."""
import argparse
import json

import torch

from layers import downsample
from zole.checkpoint import read_checkpoint
from zole.cli import add_dataclass_arguments
from zole.config import DISPNET_LOSS_WEIGHTS
from zole.training.losses import full_resolution, multiscale_l1_loss
from zole.training.pretrain import PretrainRun, pretrain, resolve_run


def test_multiscale_loss_matches_the_caffe_definition():
    torch.manual_seed(0)
    gt = torch.rand(2, 1, 64, 128) * 20
    gt[0, 0, :, :5] = float("nan")
    preds = [-torch.rand(2, 1, 64 // s, 128 // s) * 20 for s in (64, 32, 16, 8, 4, 2)]
    preds[3][0, 0, 0, 0] = 1.0  # positive: NegReLU clamps it to 0
    total, terms = multiscale_l1_loss(preds, gt)
    expected = 0.0
    for pred, weight in zip(preds, DISPNET_LOSS_WEIGHTS):
        target = -downsample(gt, pred.shape[-2], pred.shape[-1])
        valid = torch.isfinite(target)
        diff = (pred.clamp(max=0) - target)[valid].abs()
        expected += weight * diff.sum() / valid.sum()
    assert torch.allclose(total, expected, rtol=1e-5)
    assert len(terms) == 6 and all(t > 0 for t in terms)


def test_full_resolution_is_positive_and_full_size():
    flow = -torch.rand(1, 1, 32, 48) * 5
    out = full_resolution(flow, (64, 96))
    assert out.shape == (1, 1, 64, 96) and (out >= 0).all() and out.max() > 0


def test_pretrain_tool_records_its_recipe(tmp_path):
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, PretrainRun)
    args = parser.parse_args(["--preset", "cpu", "--width", "0.125", "--iterations", "2", "--val-every", "2",
                              "--num-pairs", "4", "--val-pairs", "2", "--image-size", "64", "128",
                              "--crop", "64", "128", "--batch-size", "2", "--threads", "1",
                              "--device", "cpu", "--out", str(tmp_path)])
    run = resolve_run(args)
    assert run.recipe.lr_steps == (8_000, 11_000, 13_500, 15_000) and run.recipe.iterations == 2
    result = pretrain(run, argv=["tools/pretrain.py", "--preset", "cpu"], progress=False)
    assert result.iteration == 2
    saved = read_checkpoint(tmp_path / "best.pt")
    meta = saved["metadata"]
    assert meta["command"].startswith("python tools/pretrain.py") and meta["seed"] == 0
    assert "commit" in meta and meta["recipe"]["width"] == 0.125
    assert saved["config"] == {"arch": "DispNetC", "width": 0.125}
    assert abs(sum(saved["mean"]) / 3 - 0.5) < 0.4 and saved["mean"] != [0.0, 0.0, 0.0]
    rows = [json.loads(line) for line in open(tmp_path / "log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2] and all("loss1" in r for r in rows)
    assert json.load(open(tmp_path / "config.json"))["width"] == 0.125
