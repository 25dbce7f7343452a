"""Supervised pretraining: the Caffe six-scale loss, seconds-long runs of the tool, the preset
rule, the checks before the data is built, what --resume may change, SIGKILL and SIGTERM."""
import argparse
import json
import os
import re
import subprocess
import sys
import time

import pytest
import torch

from layers import downsample
from zole.checkpoint import read_checkpoint
from zole.cli import UserError, add_dataclass_arguments
from zole.config import DISPNET_LOSS_WEIGHTS
from zole.training.losses import full_resolution, multiscale_l1_loss
from zole.training import pretrain as pretrain_module
from zole.training.pretrain import PretrainRun, add_arguments, pretrain, resolve_run

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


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


def _args(*argv):
    parser = argparse.ArgumentParser()
    add_arguments(parser)  # as tools/pretrain.py builds it
    return parser.parse_args(list(argv))


def test_the_preset_is_cpu_unless_paper_is_asked_for():
    for argv in ([], ["--seed", "1"], ["--width", "0.5"]):
        run = resolve_run(_args(*argv))
        assert run.preset == "cpu" and run.recipe.iterations == 16_000 and run.recipe.batch_size == 4, argv
    assert resolve_run(_args("--seed", "1")).width == 0.25
    paper = resolve_run(_args("--preset", "paper", "--seed", "1"))
    assert paper.preset == "paper" and paper.recipe.iterations == 1_200_000 and paper.width == 1.0
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    shown = " ".join(parser.format_help().split())
    assert "(default: cpu)" in shown and "default: paper" not in shown
    assert "--iterations ITERATIONS (default: 16000; --preset paper: 1200000)" in shown


def _tiny(out, *extra):
    return ["--width", "0.125", "--num-pairs", "4", "--val-pairs", "2", "--image-size", "64", "128",
            "--crop", "64", "128", "--batch-size", "2", "--threads", "1", "--device", "cpu",
            "--out", str(out), *extra]


@pytest.mark.parametrize("flags, message", [
    (["--iterations", "-1"], "--iterations must be >= 1, got -1"),
    (["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (["--device", "bogus"], "--device bogus: not a device; give auto, cpu, cuda or cuda:N"),
    (["--crop", "64", "100"], "--crop 64 100: DispNetC needs positive multiples of 64"),
    (["--resume", "--overwrite"], "--resume and --overwrite"),
    (["--resume"], "--resume: {out}/last.pt does not exist"),
    (["--out", "{file}"], "--out {file} is a file, not a folder"),
    (["--out", "{run}"], "--out {run} already holds a run (log.jsonl): continue it with --resume"),
])
def test_flags_and_out_are_checked_before_the_data_is_built(tmp_path, monkeypatch, flags, message):
    def no_data(*args, **kwargs):
        raise AssertionError("the data was built before the arguments were checked")

    monkeypatch.setattr(pretrain_module, "make_dataset", no_data)
    (tmp_path / "file").write_text("a file")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "log.jsonl").write_text('{"iteration": 1}\n')
    paths = {"out": tmp_path / "out", "file": tmp_path / "file", "run": tmp_path / "run"}
    flags = [flag.format(**paths) for flag in flags]
    with pytest.raises(UserError, match="^" + re.escape(message.format(**paths))):
        pretrain(resolve_run(_args(*_tiny(tmp_path / "out", *flags))), argv=["test"], progress=False)
    assert not (tmp_path / "out").exists()
    assert (tmp_path / "run" / "log.jsonl").read_text() == '{"iteration": 1}\n'


def test_resume_may_change_the_schedule_and_nothing_else(tmp_path):
    run = resolve_run(_args(*_tiny(tmp_path, "--iterations", "2", "--val-every", "0")))
    pretrain(run, argv=["test"], progress=False)
    with pytest.raises(UserError, match=re.escape("--lr 0.0004 (the run) vs 0.001 (now); --num-pairs 4 "
                                                  "(the run) vs 3 (now). A resume may change only "
                                                  "--iterations, --lr-steps, --val-every, --threads, --workers, --device;")):
        pretrain(resolve_run(_args(*_tiny(tmp_path, "--iterations", "3", "--resume", "--num-pairs",
                                          "3", "--lr", "1e-3"))), argv=["test"], progress=False)
    # how a time-limited run is shortened: a new end and new lr steps
    shortened = resolve_run(_args(*_tiny(tmp_path, "--resume", "--iterations", "3", "--lr-steps", "1", "2",
                                         "--val-every", "3")))
    result = pretrain(shortened, argv=["test"], progress=False)
    assert result.iteration == 3 and not result.stopped_early
    rows = [json.loads(line) for line in open(tmp_path / "log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2, 3] and rows[2]["lr"] == pytest.approx(4e-4 * 0.25)
    assert read_checkpoint(tmp_path / "last.pt")["metadata"]["recipe"]["recipe"]["lr_steps"] == [1, 2]


def _wait_for(condition, process, timeout=240):
    began = time.monotonic()
    while not condition():
        assert process.poll() is None, process.communicate()[1][-2000:]
        assert time.monotonic() - began < timeout, "timed out"
        time.sleep(0.2)


def _iterations(path):
    rows = []
    for line in open(path):
        try:
            rows.append(json.loads(line)["iteration"])
        except ValueError:
            pass
    return rows


def test_sigkill_then_resume_then_sigterm(tmp_path, stop_with_sigterm):
    """SIGKILL leaves a stale lock (and maybe half a save, faked here); the resume takes the
    lock over, removes the leftovers, cuts the log back to the checkpoint; SIGTERM then saves
    last.pt and exits 143."""
    command = [sys.executable, os.path.join(ROOT, "tools", "pretrain.py"),
               *_tiny(tmp_path, "--iterations", "100000", "--val-every", "1", "--val-pairs", "1")]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    first = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: (tmp_path / "last.pt").exists(), first)
    finally:
        first.kill()
        first.communicate()
    assert (tmp_path / "train.lock").read_text().strip() == str(first.pid)
    orphan = tmp_path / f".last.pt.{first.pid}.0badc0de.tmp"
    orphan.write_bytes(b"half a checkpoint")
    saved = read_checkpoint(tmp_path / "last.pt")["training_state"]["iteration"]

    second = subprocess.Popen(command + ["--resume"], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    out, err = stop_with_sigterm(
        second, lambda: max(_iterations(tmp_path / "log.jsonl"), default=0) >= saved + 2)
    assert not orphan.exists()
    assert second.returncode == 143, err[-2000:]
    assert "pretraining stopped (last.pt saved; continue with --resume)" in out
    logged = _iterations(tmp_path / "log.jsonl")
    assert logged == list(range(1, len(logged) + 1))  # no row twice
    assert read_checkpoint(tmp_path / "last.pt")["training_state"]["iteration"] == logged[-1]
    assert not (tmp_path / "train.lock").exists()
