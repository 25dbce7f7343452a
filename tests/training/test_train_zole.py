"""Algorithm 1 end to end on tiny data: presets, modes, batch mix, test scale, exact resume
(and what it refuses), NaN guard, SIGTERM, DDP equivalence."""
import argparse
import dataclasses
import hashlib
import json
import math
import os
import re
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from zole.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from zole.cli import UserError, with_leaves
from zole.data import MixedStereo
from zole.evaluation import model_predictor
from zole.inference import predict_tensor
from zole.models import make_trainable
from zole.training import zole_train
from zole.training.engine import TrainingDiverged
from zole.training.presets import DEMO_CHANGES, DEMO_ITERATIONS
from zole.training.stream import BatchStream
from zole.training.zole_train import (ZoleRun, ZoomTeacher, cpu_preset, pseudo_ground_truth,
                                      resolve_run, train_zole)


ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _parser():
    parser = argparse.ArgumentParser()
    zole_train.add_arguments(parser)  # as tools/train_zole.py builds it
    return parser


def _run(argv):
    return resolve_run(_parser().parse_args(argv))


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _weights(path):
    return read_checkpoint(path)["state_dict"]


def test_defaults_are_the_papers():
    cfg = ZoleRun().zole
    assert (cfg.iterations, cfg.batch_size, cfg.solver.lr, cfg.zoom, cfg.val_every) == (10_000, 6, 5e-5, 1.5, 500)
    assert (cfg.graph_weight, cfg.synthetic_weight, cfg.crop) == (1.5, 1.2, (640, 640))
    cpu = _run(["--preset", "cpu"])
    assert cpu.zole.solver.lr == 5e-5 and cpu.zole.zoom == 1.5 and cpu.zole.iterations < 10_000
    assert _run(["--preset", "cpu", "--iterations", "7"]).zole.iterations == 7  # flags beat the preset


def test_the_preset_is_cpu_unless_paper_is_asked_for():
    # any flag at all used to switch to the paper's values
    for argv in ([], ["--seed", "1"], ["--mode", "zole-s", "--lr", "1e-4"]):
        run = _run(argv)
        assert run.preset == "cpu" and run == dataclasses.replace(
            cpu_preset(ZoleRun()), seed=run.seed, zole=run.zole), argv
        assert (run.zole.iterations, run.image_size, run.num_target) == (360, (320, 320), 400)
    demo = _run(["--preset", "demo"])  # make demo's: the cpu preset, two changes, its lr, 600 its
    assert demo == dataclasses.replace(with_leaves(cpu_preset(ZoleRun()), {
        **DEMO_CHANGES, "iterations": DEMO_ITERATIONS}), preset="demo")
    assert demo.zole.iterations == 600 and "iterations" not in DEMO_CHANGES  # reproduce's row: 360
    assert (demo.zole.pseudo_level, demo.zole.target_scale, demo.proxy_max_disparity) == ("sgbm", 4 / 3, 48)
    assert demo.zole.solver.lr == 2.5e-5 and cpu_preset(ZoleRun()).zole.solver.lr == 5e-5
    assert (demo.num_val, demo.num_test, zole_train.num_test_pairs(demo)) == (96, 48, 48)
    assert (demo.zole.synthetic_scale, demo.zole.val_every) == (4 / 3, 120)
    assert demo.zole.blend == 0.7 and cpu_preset(ZoleRun()).zole.blend == 1  # the paper: best.pt
    assert demo.zole.target_fraction == 0.38 and cpu_preset(ZoleRun()).zole.target_fraction == pytest.approx(0.19, abs=0.002)
    assert demo.zole.target_texture == 6.0 and cpu_preset(ZoleRun()).zole.target_texture == 0
    assert demo.zole.sgbm_disagreement == 3.0 and cpu_preset(ZoleRun()).zole.sgbm_disagreement == 0
    assert zole_train.num_test_pairs(dataclasses.replace(demo, num_test=None)) == 96  # --num-val's
    paper = _run(["--preset", "paper", "--seed", "1"])
    assert paper.preset == "paper" and paper == dataclasses.replace(ZoleRun(), seed=1)
    shown = " ".join(_parser().format_help().split())
    assert "(default: cpu)" in shown and "default: paper" not in shown
    assert "--iterations ITERATIONS (default: 360; --preset paper: 10000; --preset demo: 600)" in shown
    assert "--zoom ZOOM (default: 1.5) " in shown  # the same in both presets: said once
    assert "(default: the shipped zole_dispnetc.pt) --target" in shown  # no "(default: None)" after it


def test_batch_mix_and_test_scale_defaults_are_the_papers_in_both_presets():
    for run in (_run(["--preset", "paper"]), _run(["--preset", "cpu"])):
        assert run.zole.batch_mix == "fraction"
        assert run.zole.target_fraction == pytest.approx(1900 / 9900)  # 0.19
        assert run.zole.test_scale == pytest.approx(1024 / 768)
    cpu = _run(["--preset", "cpu"])
    # the pools keep the paper's 1900 : 8000, so --batch-mix list gives the same share
    assert cpu.num_target / (cpu.num_target + cpu.num_synthetic) == pytest.approx(1900 / 9900, abs=1e-3)
    assert round(cpu.zole.test_scale * cpu.image_size[0]) == 427
    flagged = _run(["--preset", "cpu", "--target-fraction", "0.5", "--batch-mix", "list", "--test-scale", "1"])
    assert (flagged.zole.target_fraction, flagged.zole.batch_mix, flagged.zole.test_scale) == (0.5, "list", 1.0)


def _target_counts(run, batches):
    """Target pairs in each of the first ``batches`` batches of the run's stream (roles only:
    no pair is rendered)."""
    train, shuffle, _ = zole_train._datasets(run)
    stream = BatchStream(train, run.zole.batch_size, zole_train._draw_seed(run), shuffle=shuffle)
    counts, current = [], None
    for iteration in range(batches):
        count = 0
        for epoch, index in stream.indices(iteration):
            if epoch != current:
                train.set_epoch(epoch)
                current = epoch
            count += bool(train.is_target[index])
        counts.append(count)
    return np.array(counts)


@pytest.mark.parametrize("mode", ["zole", "tonioni"])
def test_batch_mix_follows_the_target_fraction(tiny_checkpoint, tiny_args, tmp_path, mode):
    # 6 target and 6 synthetic pairs: the literal list would be half target
    args = lambda *extra: tiny_args(tiny_checkpoint, tmp_path, "--mode", mode, *extra)  # noqa: E731
    counts = _target_counts(_run(args()), 1000)
    assert counts.mean() / 4 == pytest.approx(1900 / 9900, abs=0.01)
    assert set(counts.tolist()) >= {0, 1, 2}  # per-batch counts vary, as in a shuffled list
    assert np.array_equal(_target_counts(_run(args()), 1000), counts)  # deterministic per seed
    assert not np.array_equal(_target_counts(_run(args("--seed", "1")), 1000), counts)
    # --batch-seed varies the draws alone: the batches change, the pairs stay --seed's
    assert not np.array_equal(_target_counts(_run(args("--batch-seed", "1")), 1000), counts)
    assert np.array_equal(_target_counts(_run(args("--batch-seed", "0")), 1000), counts)
    val = [zole_train._datasets(_run(args(*extra)))[2][0]["left"]
           for extra in ((), ("--batch-seed", "1"), ("--seed", "1"))]
    assert np.array_equal(val[0], val[1]) and not np.array_equal(val[0], val[2])
    half = _target_counts(_run(args("--target-fraction", "0.5")), 1000)
    assert half.mean() / 4 == pytest.approx(0.5, abs=0.01)
    listed = _target_counts(_run(args("--batch-mix", "list", "--num-target", "2")), 1000)
    assert listed.mean() / 4 == pytest.approx(2 / 8, abs=0.01)  # the pools' share


def test_dispnetc80_batches_stay_synthetic(tiny_checkpoint, tiny_args, tmp_path):
    train, shuffle, _ = zole_train._datasets(_run(tiny_args(tiny_checkpoint, tmp_path, "--mode", "dispnetc-80")))
    assert shuffle and not isinstance(train, MixedStereo)


@pytest.mark.parametrize("flags, message", [
    (["--target-fraction", "1"], "--target-fraction must be a number with 0 < F < 1, got 1.0"),
    (["--iterations", "-3"], "--iterations must be >= 1, got -3"),
    (["--iterations", "0"], "--iterations must be >= 1, got 0"),
    (["--zoom", "0"], "--zoom must be > 0, got 0.0"),
    (["--zoom", "-1.5"], "--zoom must be > 0"),
    (["--batch-size", "0"], "--batch-size must be >= 1"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--batch-seed", "-2"], "--batch-seed must be >= 0, got -2"),
    (["--pseudo-check", "-1"], "--pseudo-check must be >= 0 (0: off), got -1.0"),
    (["--pseudo-check", "nan"], "--pseudo-check must be >= 0 (0: off), got nan"),
    (["--device", "bogus"], "--device bogus: not a device"),
    (["--resume", "--overwrite"], "--resume and --overwrite"),
    (["--target-scale", "0"], "--target-scale must be > 0, got 0.0"),
    (["--target-scale", "0.5"], "--crop 64 64 is larger than the target pairs at --target-scale 0.5 (48 x 64)"),
    (["--synthetic-scale", "-1"], "--synthetic-scale must be > 0, got -1.0"),
    (["--synthetic-scale", "0.5"], "--crop 64 64 is larger than the synthetic pairs at --synthetic-scale 0.5 (48 x 64)"),
    (["--blend", "0"], "--blend must be in (0, 1] (1: best.pt's weights), got 0.0"),
    (["--blend", "1.5"], "--blend must be in (0, 1] (1: best.pt's weights), got 1.5"),
    (["--weight-average", "1"], "--weight-average must be in [0, 1) (0: off), got 1.0"),
    (["--weight-average", "-0.5"], "--weight-average must be in [0, 1) (0: off), got -0.5"),
    (["--sgbm-disagreement", "-1"], "--sgbm-disagreement must be >= 0 (0: off), got -1.0"),
    (["--sgbm-disagreement", "3"], "--sgbm-disagreement needs --pseudo-level sgbm or sgbm-scale (got zoomed)"),
    (["--target-texture", "-1"], "--target-texture must be >= 0 (0: off), got -1.0"),
    (["--target-texture", "3", "--mode", "dispnetc-80"], "--target-texture weights the L1 to D: it needs --mode zole or zole-s (got dispnetc-80)"),
])
def test_bad_flags_are_refused_before_any_work(tiny_checkpoint, tiny_args, tmp_path, flags, message):
    out = tmp_path / "out"
    with pytest.raises(UserError, match="^" + re.escape(message)):
        train_zole(_run(tiny_args(tiny_checkpoint, out, *flags)), argv=["test"], progress=False)
    assert not out.exists()


@pytest.mark.parametrize("field, value, message", [
    ("pseudo_level", "median",
     "--pseudo-level must be one of zoomed, unzoomed, photometric, sgbm, sgbm-scale, got 'median'"),
    ("lr_policy", "step", "--lr-policy must be one of fixed, cosine, got 'step'"),
    ("synthetic_loss", "coarse", "--synthetic-loss must be one of final, multiscale, got 'coarse'"),
])
def test_an_unknown_choice_is_refused_through_the_api(tiny_checkpoint, tiny_args, tmp_path, field,
                                                     value, message):
    run = _run(tiny_args(tiny_checkpoint, tmp_path / "out"))  # argparse's choices guard the CLI
    run = dataclasses.replace(run, zole=dataclasses.replace(run.zole, **{field: value}))
    with pytest.raises(UserError, match="^" + re.escape(message)):
        train_zole(run, argv=["test"], progress=False)
    assert not (tmp_path / "out").exists()


def test_coarse_synthetic_loss_is_pretrainings_coarse_terms_on_the_synthetic_pairs():
    from zole.training.losses import multiscale_l1_loss
    generator = torch.Generator().manual_seed(0)
    size = 64
    predictions = [-4 * torch.rand(3, 1, size >> k, size >> k, generator=generator)
                   for k in range(6, 0, -1)]  # predict_flow6 .. predict_flow1, negative
    truth = 4 * torch.rand(3, 1, size, size, generator=generator)
    truth[0, 0, :5] = float("nan")
    synthetic = torch.tensor([True, False, True])
    term, count = zole_train.coarse_synthetic_loss(predictions, truth, synthetic, 1.2)
    _, terms = multiscale_l1_loss([p[synthetic] for p in predictions], truth[synthetic])
    assert float(term) == pytest.approx(1.2 * 0.2 * sum(terms[:-1]), rel=1e-5)
    assert count == float(torch.isfinite(truth[synthetic]).sum())
    assert zole_train.coarse_synthetic_loss(predictions, truth, torch.zeros(3, dtype=torch.bool), 1.2) is None


def test_synthetic_loss_multiscale_runs_through_the_cli_and_logs_its_term(tiny_checkpoint, tiny_args, tmp_path):
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2", "--mode", "dispnetc-80",
                         "--synthetic-loss", "multiscale"))
    train_zole(run, argv=["test"], progress=False)
    rows = [json.loads(line) for line in open(tmp_path / "log.jsonl")]
    assert len(rows) == 2 and all(row["coarse"] > 0 and math.isfinite(row["loss"]) for row in rows)
    assert all(row["loss"] == pytest.approx(row["l1"] + row["coarse"], rel=1e-5) for row in rows)
    assert json.loads((tmp_path / "config.json").read_text())["zole"]["synthetic_loss"] == "multiscale"


def test_blended_weights_lie_between_the_start_and_the_adapted_weights():
    start = {"w": torch.zeros(3), "b": torch.full((2,), 4.0), "count": torch.tensor(5)}
    adapted = {"w": torch.ones(3), "b": torch.full((2,), 2.0), "count": torch.tensor(9)}
    mixed = zole_train.blended_weights(start, adapted, 0.7)
    assert torch.allclose(mixed["w"], torch.full((3,), 0.7)) and torch.allclose(mixed["b"], torch.full((2,), 2.6))
    assert int(mixed["count"]) == 9  # not floating point: the adapted network's
    assert all(torch.equal(zole_train.blended_weights(start, adapted, 1.0)[k], adapted[k]) for k in adapted)
    with pytest.raises(ValueError, match="not the same network"):
        zole_train.blended_weights({"w": torch.zeros(3)}, adapted, 0.5)


@pytest.mark.parametrize("share", [1.0, 0.25])
def test_a_run_hands_on_best_pt_blended_with_the_start(tiny_checkpoint, tiny_args, tmp_path, share):
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2", "--val-every", "1",
                         "--blend", str(share)))
    train_zole(run, argv=["test"], progress=False)
    start = load_checkpoint(tiny_checkpoint).state_dict()
    best = load_checkpoint(str(tmp_path / "best.pt")).state_dict()
    adapted = load_checkpoint(str(tmp_path / zole_train.ADAPTED)).state_dict()
    moved = [k for k in best if best[k].is_floating_point() and not torch.equal(best[k], start[k])]
    assert moved  # best.pt is not the start, so the blend is seen
    for key in moved:
        assert torch.allclose(adapted[key], (1 - share) * start[key] + share * best[key], atol=1e-6)
    metadata = read_checkpoint(str(tmp_path / zole_train.ADAPTED))["metadata"]
    assert (metadata["blend"], metadata["blended_from"]) == (share, "best.pt")
    assert metadata["recipe"]["zole"]["blend"] == share


def test_a_finished_run_is_blended_anew_by_resume(tiny_checkpoint, tiny_args, tmp_path):
    args = lambda *extra: tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2",  # noqa: E731
                                    "--val-every", "1", *extra)
    train_zole(_run(args()), argv=["test"], progress=False)
    best = load_checkpoint(str(tmp_path / "best.pt")).state_dict()
    assert all(torch.equal(value, best[key]) for key, value in
               load_checkpoint(str(tmp_path / zole_train.ADAPTED)).state_dict().items())
    train_zole(_run(args("--resume", "--blend", "0.5")), argv=["test"], progress=False)
    start = load_checkpoint(tiny_checkpoint).state_dict()
    adapted = load_checkpoint(str(tmp_path / zole_train.ADAPTED)).state_dict()
    assert torch.equal(load_checkpoint(str(tmp_path / "best.pt")).state_dict()["conv1.weight"],
                       best["conv1.weight"])  # the training did not move
    assert torch.allclose(adapted["conv1.weight"], 0.5 * (start["conv1.weight"] + best["conv1.weight"]),
                          atol=1e-6)


def test_a_zoom_below_one_warns(tiny_args, tmp_path, capsys):
    run = _run(tiny_args(str(tmp_path / "absent.pt"), tmp_path / "out", "--zoom", "0.5"))
    with pytest.raises(FileNotFoundError):  # warned first, then stopped by the checkpoint
        train_zole(run, argv=["test"], progress=False)
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["warning: --zoom 0.5 < 1 shrinks the pairs for the pseudo ground truth (eq. 1), "
                     "the opposite of the paper's zoom-in (1.5)"]
    _run(tiny_args(str(tmp_path / "absent.pt"), tmp_path / "out", "--zoom", "1"))
    assert capsys.readouterr().err == ""


def test_validation_feeds_the_network_at_the_test_scale(tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    scales = []
    real = zole_train.model_predictor

    def recording(model, *args, **kwargs):
        scales.append(kwargs.get("scale"))
        return real(model, *args, **kwargs)

    monkeypatch.setattr(zole_train, "model_predictor", recording)
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2", "--test-scale", "1.5"))
    train_zole(run, argv=["test"], progress=False)
    assert scales == [1.5, 1.5]  # iterations 0 and 2


def test_model_predictor_scale_feeds_the_scaled_size(tiny_checkpoint):
    model = load_checkpoint(tiny_checkpoint)
    seen = []
    model.register_forward_pre_hook(lambda module, inputs: seen.append(tuple(inputs[0].shape[-2:])))
    torch.manual_seed(0)
    left, right = torch.rand(2, 3, 96, 128) * 255, torch.rand(2, 3, 96, 128) * 255
    scaled = model_predictor(model, scale=4 / 3)(left, right)
    assert seen == [(128, 192)]  # 128 x 171, adapted to multiples of 64
    fixed = model_predictor(model, resolution=(128, 171))(left, right)
    assert scaled.shape == (2, 1, 96, 128) and torch.equal(scaled, fixed)
    assert not torch.equal(scaled, model_predictor(model)(left, right))
    with pytest.raises(ValueError, match="not both"):
        model_predictor(model, resolution=(128, 171), scale=1.5)


def test_unzoomed_pseudo_level_keeps_the_zoomed_shape_at_the_plain_mean(tiny_checkpoint):
    model = load_checkpoint(tiny_checkpoint)
    with torch.no_grad():  # predict_flow1 (Convolution11) biased to a positive disparity
        model.Convolution11.bias.fill_(-4.0)
    torch.manual_seed(0)
    left, right = torch.rand(2, 3, 64, 128) * 255, torch.rand(2, 3, 64, 128) * 255
    zoomed = pseudo_ground_truth(model, left, right, 1.5)
    assert torch.equal(zoomed, predict_tensor(model, left, right, zoom=1.5))  # eq. (1)
    unzoomed = pseudo_ground_truth(model, left, right, 1.5, "unzoomed")
    plain = predict_tensor(model, left, right)
    for pair in range(2):
        factor = plain[pair].mean() / zoomed[pair].mean()
        assert not torch.isclose(factor, torch.tensor(1.0), atol=1e-3)  # the case tests something
        assert torch.allclose(unzoomed[pair], zoomed[pair] * factor, rtol=1e-5)
        assert torch.isclose(unzoomed[pair].mean(), plain[pair].mean(), rtol=1e-5)
    assert torch.equal(pseudo_ground_truth(model, left, right, 1, "unzoomed"), plain)
    with pytest.raises(ValueError, match="level must be one of zoomed, unzoomed, photometric"):
        pseudo_ground_truth(model, left, right, 1.5, "median")
    with torch.no_grad():  # a D with no positive mean (a collapsed network) is left as it is
        model.Convolution11.bias.fill_(4.0)
    assert torch.equal(pseudo_ground_truth(model, left, right, 1.5, "unzoomed"),
                       predict_tensor(model, left, right, zoom=1.5))


def _shifted_pairs(shifts, height=24, width=96, seed=0):
    """Left views that are their right views moved right by ``shifts`` pixels: the true
    disparity of pair k is shifts[k] on every pixel past it."""
    generator = torch.Generator().manual_seed(seed)
    right = torch.rand(len(shifts), 3, height, width + max(shifts), generator=generator) * 255
    right = torch.nn.functional.avg_pool2d(right, 3, stride=1, padding=1)  # smooth enough to interpolate
    left = torch.stack([view[..., max(shifts) - shift:max(shifts) - shift + width] for view, shift in zip(right, shifts)])
    return left, right[..., max(shifts):max(shifts) + width].contiguous()


def test_photometric_level_finds_each_pairs_disparity_scale():
    left, right = _shifted_pairs([6, 4])
    guess = torch.full((2, 1, 24, 96), 5.0)  # 6/5 and 4/5 of the truth
    factors = zole_train.photometric_level(left, right, guess)
    assert factors.shape == (2, 1, 1, 1)
    assert (guess * factors).flatten(1).mean(1).tolist() == pytest.approx([6.0, 4.0], abs=0.1)
    assert zole_train.photometric_level(left, right, torch.tensor([6.0, 4.0]).view(2, 1, 1, 1).expand(2, 1, 24, 96)
                                        ).flatten().tolist() == pytest.approx([1.0, 1.0], abs=0.02)


def test_photometric_pseudo_level_rescales_eq_1_by_the_images(monkeypatch):
    left, right = _shifted_pairs([6, 4])
    asked = []

    def fake_eq_1(model, l, r, zoom=1.0):  # D in the pair's pixels: 5 everywhere
        asked.append(zoom)
        return torch.full((2, 1, 24, 96), 5.0)

    monkeypatch.setattr(zole_train, "predict_tensor", fake_eq_1)
    d = zole_train.pseudo_ground_truth(None, left, right, 1.5, "photometric")
    assert asked == [1.5] and d.flatten(1).mean(1).tolist() == pytest.approx([6.0, 4.0], abs=0.1)


def test_left_right_check_keeps_d_where_the_two_views_agree(monkeypatch):
    # left D = 4 everywhere; right D = 4 except 9 on columns 20..29: the left pixels whose match
    # x - 4 falls there (x = 24..33) fail, as do x < 4, whose match leaves the right image
    h, w = 6, 48
    left, right = torch.rand(2, 3, h, w) * 255, torch.rand(2, 3, h, w) * 255
    fine = torch.full((2, 1, h, w), 4.0)
    right_view = torch.full((2, 1, h, w), 4.0)
    right_view[..., 20:30] = 9.0
    right_view[1, ..., 40:] = 4.5  # within 1 px: agrees
    seen = []

    def stub(model, a, b, zoom, level, max_disparity):
        seen.append((a, b, zoom, level))
        return right_view.flip(-1)  # the mirrored pair's positive disparity

    monkeypatch.setattr(zole_train, "pseudo_ground_truth", stub)
    checked = zole_train.left_right_checked("model", left, right, fine, 1.5, 1.0, "zoomed")
    (a, b, zoom, level), = seen
    assert torch.equal(a, right.flip(-1)) and torch.equal(b, left.flip(-1)) and (zoom, level) == (1.5, "zoomed")
    expected = torch.ones(w, dtype=torch.bool)
    expected[:4] = False
    expected[24:34] = False
    assert torch.equal(torch.isfinite(checked), expected.expand(2, 1, h, w))
    assert torch.equal(checked[torch.isfinite(checked)], fine[torch.isfinite(checked)])
    wide = zole_train.left_right_checked("model", left, right, fine, 1.5, 5.0)  # 9 - 4 <= 5
    assert int(torch.isnan(wide).sum()) == 2 * h * 4


def test_l1_line_fits_through_outliers_and_falls_back_to_a_scale():
    rng = np.random.default_rng(0)
    x = rng.uniform(1, 20, 2000)
    y = 1.25 * x - 0.8
    y[:300] = rng.uniform(0, 40, 300)  # 15% of the pairs' pixels wrong: L1 ignores them
    assert zole_train.l1_line(x, y) == pytest.approx((1.25, -0.8), abs=0.02)
    assert abs(np.polyfit(x, y, 1)[1] + 0.8) > 0.5  # least squares does not
    flat = np.full(100, 5.0)  # a fronto-parallel surface: no slope to fit, a scale
    assert zole_train.l1_line(flat, np.full(100, 6.0)) == pytest.approx((1.2, 0.0))
    assert zole_train.l1_line(np.zeros(0), np.zeros(0)) == (1.0, 0.0)


def test_l1_line_through_the_origin_fits_a_scale_alone():
    rng = np.random.default_rng(0)
    x = rng.uniform(1, 20, 2000)
    y = 1.25 * x
    y[:300] = rng.uniform(0, 40, 300)  # the same 15% wrong pixels
    a, b = zole_train.l1_line(x, y, through_origin=True)
    assert b == 0.0 and a == pytest.approx(1.25, abs=0.01)
    # an offset in y is not taken up as an intercept: the scale alone moves
    shifted_a, shifted_b = zole_train.l1_line(x, 1.25 * x + 1.0, through_origin=True)
    assert shifted_b == 0.0 and shifted_a > 1.3
    assert zole_train.l1_line(x, 1.25 * x + 1.0) == pytest.approx((1.25, 1.0), abs=0.01)


def _two_plane_pair(height=48, width=128, near=10, far=4, seed=0):
    """Left view: the right view moved by ``far`` pixels on its left half and ``near`` on
    its right half; the true disparity map with it."""
    generator = torch.Generator().manual_seed(seed)
    right = torch.rand(1, 3, height, width + near, generator=generator) * 255
    right = torch.nn.functional.avg_pool2d(right, 3, stride=1, padding=1)
    truth = torch.full((1, 1, height, width), float(far))
    truth[..., width // 2:] = float(near)
    columns = torch.arange(width) + near - truth[0, 0, 0].long()
    left = right[..., columns]
    return left.contiguous(), right[..., near:].contiguous(), truth


def test_sgbm_pseudo_level_maps_d_onto_the_matchers_disparity(monkeypatch):
    left, right, truth = _two_plane_pair()
    squeezed = 0.7 * truth + 1.5  # a D that compresses the range: level and spread wrong
    monkeypatch.setattr(zole_train, "predict_tensor", lambda model, l, r, zoom=1.0: squeezed)
    d = zole_train.pseudo_ground_truth(None, left, right, 1.5, "sgbm", max_disparity=16)
    inside = (slice(None), slice(None), slice(8, -8), slice(24, -8))  # off SGBM's search border
    assert (d - truth)[inside].abs().median() < 0.2
    assert (squeezed - truth)[inside].abs().median() > 1.0  # the case tests something
    blank = torch.full_like(left, 128.0)  # SGBM finds nothing on a blank pair: D as it was
    assert torch.equal(zole_train.sgbm_calibrated(blank, blank, squeezed, 16), squeezed)


def test_sgbm_check_unlabels_only_where_the_matcher_disagrees_grossly():
    """--sgbm-disagreement: on a two-plane pair that SGBM matches, a D right on the planes
    keeps its labels, and a D wrong by 6 px on part of the near plane loses them there only."""
    left, right, truth = _two_plane_pair()
    matched = zole_train.sgbm_disparity(left, right, 16)
    kept = zole_train.sgbm_checked(truth.clone(), matched, 3.0)
    inside = (slice(None), slice(None), slice(8, -8), slice(24, -8))  # off SGBM's search border
    assert not torch.isnan(kept[inside]).any()
    wrong = truth.clone()
    wrong[..., 16:32, 80:112] -= 6.0  # the near plane read as far as the background
    checked = zole_train.sgbm_checked(wrong, matched, 3.0)
    region = torch.zeros_like(truth, dtype=torch.bool)
    region[..., 16:32, 80:112] = True
    assert torch.isnan(checked[region]).float().mean() > 0.9
    assert not torch.isnan(checked[inside][~region[inside]]).any()
    assert torch.equal(checked[~torch.isnan(checked)], wrong[~torch.isnan(checked)])
    loose = zole_train.sgbm_checked(wrong, matched, 8.0)  # 6 px is within 8
    assert not torch.isnan(loose[inside]).any()


def test_sgbm_scale_pseudo_level_maps_d_by_a_scale_that_keeps_zero_at_zero(monkeypatch):
    """--pseudo-level sgbm-scale: D times the factor that fits SGBM in L1, no intercept, so an
    offset of SGBM's (its over-estimate of small disparities) does not lift D's zeros."""
    rng = np.random.default_rng(1)
    d = torch.from_numpy(rng.uniform(0, 12, (1, 1, 40, 60)).astype(np.float32))
    d[..., :10] = 0.0  # a background at zero disparity
    answers = {}
    monkeypatch.setattr(zole_train, "baseline_predictor",
                        lambda name, **kw: (lambda left, right: torch.from_numpy(answers["sgbm"])))
    monkeypatch.setattr(zole_train, "predict_tensor", lambda model, l, r, zoom=1.0: d)
    image = torch.zeros(1, 3, 40, 60)
    answers["sgbm"] = (1.2 * d.numpy()).astype(np.float32)
    scaled = zole_train.pseudo_ground_truth(None, image, image, 1.5, "sgbm-scale", 16)
    assert torch.allclose(scaled, 1.2 * d, atol=1e-3)
    answers["sgbm"] = (1.2 * d.numpy() + 0.5).astype(np.float32)  # SGBM lifted by 0.5 px
    lifted = zole_train.pseudo_ground_truth(None, image, image, 1.5, "sgbm", 16)
    scaled = zole_train.pseudo_ground_truth(None, image, image, 1.5, "sgbm-scale", 16)
    assert float(lifted[..., :10].max()) == pytest.approx(0.5, abs=1e-3)  # the line lifts zeros
    assert float(scaled[..., :10].abs().max()) == 0.0  # the scale does not
    assert torch.allclose(scaled[..., 10:], scaled[..., 10:].new_tensor(1.2) * d[..., 10:], rtol=0.05)


def test_sgbm_pseudo_level_gives_no_label_where_the_line_is_no_level_correction(monkeypatch):
    """The guard: a slope outside SGBM_SLOPES, or a line most of SGBM's pixels disagree with,
    leaves the pair without a label (all NaN); a line within both is applied."""
    rng = np.random.default_rng(0)
    d = torch.from_numpy(rng.uniform(2, 12, (1, 1, 40, 60)).astype(np.float32))
    answers = {}
    monkeypatch.setattr(zole_train, "baseline_predictor",
                        lambda name, **kw: (lambda left, right: torch.from_numpy(answers["sgbm"])))
    image = torch.zeros(1, 3, 40, 60)

    def mapped(sgbm):
        answers["sgbm"] = sgbm.astype(np.float32)
        return zole_train.sgbm_calibrated(image, image, d, 16)

    x = d.numpy()
    assert torch.allclose(mapped(1.4 * x + 1.0), 1.4 * d + 1.0, atol=1e-3)  # a level correction
    assert torch.isnan(mapped(5.0 * x - 3.0)).all()  # slope 5: SGBM one period off, not a level
    assert torch.isnan(mapped(0.2 * x + 20.0)).all()  # slope 0.2: a degenerate fit
    noisy = 1.4 * x + 1.0
    wrong = rng.random(x.shape) < 0.6  # 60% of SGBM's pixels far off the line: no agreement
    noisy[wrong] = rng.uniform(30, 48, int(wrong.sum()))
    assert torch.isnan(mapped(noisy)).all()
    noisy[wrong & (rng.random(x.shape) < 0.5)] = np.nan  # half of them invalid: of what is
    assert torch.allclose(mapped(noisy), 1.4 * d + 1.0, atol=0.05)  # left, 57% agree: applied


def _step_with_two_target_pairs(monkeypatch, preset="demo", size=64):
    """make_step of a ZOLE run of ``preset`` (demo: --pseudo-level sgbm) on a tiny DispNetC,
    over a stream whose one batch holds two target pairs and one synthetic pair."""
    from zole.models import build_model
    from zole.training.engine import Distributed

    torch.manual_seed(0)
    model = make_trainable(build_model("DispNetC", 0.125))
    batch = {"left": torch.rand(3, 3, size, size) * 255, "right": torch.rand(3, 3, size, size) * 255,
             "disp": torch.full((3, 1, size, size), float("nan")),
             "is_synthetic": torch.tensor([False, False, True])}
    batch["disp"][2] = 3.0

    class OneBatch:
        def batch(self, iteration):
            return {k: v.clone() for k, v in batch.items()}

    run = dataclasses.replace(zole_train.presets()[preset], workers=0)
    return zole_train.make_step(run, model, model, OneBatch(), Distributed())


def test_a_target_pair_without_a_label_is_left_out_of_both_target_terms(monkeypatch):
    """make_step with --pseudo-level sgbm: the L1 ignores an unlabelled pair (all NaN D) and
    the graph term is built on the labelled pairs only; no pair labelled: no graph term."""
    seen = []
    monkeypatch.setattr(zole_train, "graph_laplacian_loss",
                        lambda current, left, curr, guide, **kw: seen.append(int(current.shape[0]))
                        or current.sum() * 0.0)
    monkeypatch.setattr(zole_train, "pseudo_ground_truth",
                        lambda model, left, right, zoom, level, md, **kw: torch.stack(
                            [torch.full_like(left[0, :1], 5.0), torch.full_like(left[0, :1], float("nan"))]))
    step = _step_with_two_target_pairs(monkeypatch)
    out = step(0)
    assert seen == [1] and torch.isfinite(out["loss"])
    assert float(out["target_mean_d"]) == pytest.approx(5.0)
    monkeypatch.setattr(zole_train, "pseudo_ground_truth",
                        lambda model, left, right, zoom, level, md, **kw: torch.full_like(left[:, :1], float("nan")))
    out = step(0)
    assert seen == [1] and float(out["graph"]) == 0.0 and "target_mean_d" not in out
    assert torch.isfinite(out["loss"]) and "diverged" not in out
    # any other level: a NaN D is no missing label but a divergence
    out = _step_with_two_target_pairs(monkeypatch, preset="cpu")(0)
    assert out["diverged"] == "the zoomed pseudo ground truth D (eq. 1)"


def test_pseudo_check_runs_and_masks_the_target_term(tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    checked = []
    real = zole_train.left_right_checked

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        checked.append(float(torch.isnan(out).float().mean()))
        return out

    monkeypatch.setattr(zole_train, "left_right_checked", spy)
    model = load_checkpoint(tiny_checkpoint)
    with torch.no_grad():  # predict_flow1 biased to a positive disparity: left borders fail
        model.Convolution11.bias.fill_(-4.0)
    biased = tmp_path / "biased.pt"
    save_checkpoint(biased, model, {"source": "test", "training": "random init, biased"})
    out = tmp_path / "checked"
    run = _run(tiny_args(str(biased), out, "--iterations", "4", "--pseudo-check", "1",
                         "--target-fraction", "0.5"))
    train_zole(run, argv=["test"], progress=False)
    assert checked and all(0 < share < 1 for share in checked)  # some pixels kept, some not
    assert json.loads((out / "config.json").read_text())["zole"]["pseudo_check"] == 1.0
    losses = [row["loss"] for row in map(json.loads, (out / "log.jsonl").read_text().splitlines())
              if "loss" in row]
    assert len(losses) == 4 and all(math.isfinite(loss) for loss in losses)
    checked.clear()
    train_zole(_run(tiny_args(tiny_checkpoint, tmp_path / "plain", "--iterations", "2")), argv=["test"], progress=False)
    assert not checked  # off by default: eq. (1) as published


def test_photometric_pseudo_level_runs_through_the_cli(tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    factors = []
    real = zole_train.photometric_level

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        factors.extend(out.flatten().tolist())
        return out

    monkeypatch.setattr(zole_train, "photometric_level", spy)
    out = tmp_path / "photometric"
    train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3", "--pseudo-level", "photometric",
                              "--target-fraction", "0.5")), argv=["test"], progress=False)
    assert factors and all(min(abs(f - s) for s in zole_train.PHOTOMETRIC_SCALES) < 1e-6 for f in factors)
    assert json.loads((out / "config.json").read_text())["zole"]["pseudo_level"] == "photometric"
    losses = [row["loss"] for row in map(json.loads, (out / "log.jsonl").read_text().splitlines())
              if "loss" in row]
    assert len(losses) == 3 and all(math.isfinite(loss) for loss in losses)


def test_zoom_teacher_keeps_its_copy_for_every_iterations_and_round_trips(tiny_checkpoint):
    model = make_trainable(load_checkpoint(tiny_checkpoint))
    assert ZoomTeacher(model, 1).at(5) is model  # Algorithm 1 as printed: the current weights
    teacher = ZoomTeacher(model, 3)
    first = teacher.at(0)
    assert first is not model and not any(p.requires_grad for p in first.parameters())
    start = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        model.conv1.weight.add_(1.0)
    assert teacher.at(1) is first and teacher.at(2) is first  # fixed between refreshes
    assert all(torch.equal(v, start[k]) for k, v in first.state_dict().items())
    saved = teacher.state_dict()
    refreshed = teacher.at(3)  # iteration 3: a copy of the weights as they are now
    assert torch.equal(refreshed.conv1.weight, model.conv1.weight)
    restored = ZoomTeacher(model, 3)
    restored.load_state_dict(saved)  # a resume at iteration 2 gets the copy of iteration 0
    assert restored.at(2).conv1.weight.equal(start["conv1.weight"])
    with pytest.raises(ValueError, match="teacher_every"):
        ZoomTeacher(model, -1)
    never = ZoomTeacher(model, 0)  # 0: one copy for the whole run
    kept = never.at(0)
    assert all(never.at(it) is kept for it in (1, 59, 60, 10_000)) and never.taken_at == 0
    late = ZoomTeacher(model, 3)
    block_0 = late.at(0)
    block_1 = late.at(4)  # iteration 3 never asked (a resume at 4): the copy is taken at 4
    assert block_1 is not block_0 and late.taken_at == 4
    assert late.at(5) is block_1 and late.taken_at == 4


def test_the_teacher_is_refreshed_on_schedule_whatever_the_batches_hold(tiny_checkpoint, tiny_args,
                                                                        tmp_path, monkeypatch):
    # a mix where most batches hold no target pair: the refresh must not wait for one
    taken = []
    real = ZoomTeacher._take

    def spy(self, iteration):
        taken.append(iteration)
        real(self, iteration)

    monkeypatch.setattr(ZoomTeacher, "_take", spy)
    run = _run(tiny_args(tiny_checkpoint, tmp_path / "out", "--iterations", "9",
                         "--teacher-every", "3", "--target-fraction", "0.05"))
    train_zole(run, argv=["test"], progress=False)
    assert taken == [0, 3, 6]
    taken.clear()
    run = _run(tiny_args(tiny_checkpoint, tmp_path / "never", "--iterations", "5",
                         "--teacher-every", "0", "--target-fraction", "0.05"))
    train_zole(run, argv=["test"], progress=False)
    assert taken == [0]


@pytest.mark.parametrize("mode", ["zole", "zole-s", "dispnetc-80", "tonioni"])
def test_modes_train_and_write_outputs(tiny_checkpoint, tiny_args, tmp_path, mode):
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2", "--mode", mode))
    model, result = train_zole(run, argv=["test"], progress=False)
    assert result.iteration == 2 and not result.stopped_early
    for name in ("config.json", "command.sh", "log.jsonl", "validation.jsonl", "best.pt", "last.pt"):
        assert (tmp_path / name).is_file(), name
    rows = [json.loads(line) for line in open(tmp_path / "log.jsonl")]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in rows)
    assert ("graph" in rows[0]) == (mode == "zole")
    if mode == "dispnetc-80":
        assert all(r["target_pairs"] == 0 for r in rows)
    else:
        assert sum(r["target_pairs"] for r in rows) > 0
        # the drift monitor: mean S and mean target on the target pairs, where a batch has some
        monitored = [r for r in rows if r["target_pairs"] > 0 and "target_mean_d" in r]
        assert monitored and all(math.isfinite(r["target_mean_s"]) and math.isfinite(r["target_mean_d"])
                                 for r in monitored)
    assert all("target_mean_s" not in r for r in rows if r["target_pairs"] == 0)
    before, after = _weights(tiny_checkpoint), _weights(tmp_path / "last.pt")
    assert not torch.equal(before["conv1.weight"], after["conv1.weight"])  # it learned something
    assert torch.equal(after["deconv5.bias"], torch.zeros_like(after["deconv5.bias"]))  # lr_mult 0


def test_pixel_graph_normalization_divides_the_graph_term_by_the_patch_pixels(
        tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    # the tiny random model predicts a constant map (s^T L s = 0): a stand-in graph term
    monkeypatch.setattr(zole_train, "graph_laplacian_loss",
                        lambda current, *args, **kwargs: (current - 7.0).square().mean())
    logged = {}
    for norm in ("patch", "pixel"):
        run = _run(tiny_args(tiny_checkpoint, tmp_path / norm, "--iterations", "3",
                             "--graph-normalization", norm, "--patch-size", "8"))
        train_zole(run, argv=["test"], progress=False)
        rows = [json.loads(line) for line in open(tmp_path / norm / "log.jsonl")]
        logged[norm] = next(row for row in rows if row["target_pairs"] > 0)  # same order in both
    assert logged["patch"]["iteration"] == logged["pixel"]["iteration"]
    assert logged["patch"]["graph"] > 0
    assert logged["pixel"]["graph"] == pytest.approx(logged["patch"]["graph"] / 64, rel=1e-4)


def test_resume_is_exact_and_refuses_other_settings(tiny_checkpoint, tiny_args, tmp_path):
    straight = _run(tiny_args(tiny_checkpoint, tmp_path / "straight", "--iterations", "4"))
    train_zole(straight, argv=["test"], progress=False)
    split_dir = tmp_path / "split"
    # validated at 1, 2, 3 here and at 4 after the resume, against 2 and 4 straight: --val-every
    # may change on --resume because it never changes the weights
    split = _run(tiny_args(tiny_checkpoint, split_dir, "--iterations", "4", "--val-every", "1"))
    _, first = train_zole(split, argv=["test"], stop_after=3, progress=False)
    assert first.stopped_early and first.iteration == 3
    with open(split_dir / "log.jsonl", "a") as handle:  # what a kill after the save would leave
        handle.write('{"iteration": 4, "loss": 9.0}\n{"iteration": 5, "l')
    with open(split_dir / "validation.jsonl", "a") as handle:
        handle.write('{"iteration": 4, "psnr": 9.0, "best": false}\n')
    before = _digest(split_dir)
    again = lambda *flags: _run(tiny_args(tiny_checkpoint, split_dir, "--iterations", "4", *flags))  # noqa: E731
    with pytest.raises(UserError, match=r"already holds a run \(last.pt, best.pt, log.jsonl, "
                                        r"validation.jsonl\): continue it with --resume, or start "
                                        r"it afresh with --overwrite"):
        train_zole(again(), argv=["test"], progress=False)
    with pytest.raises(UserError) as refused:
        train_zole(again("--resume", "--batch-size", "2", "--lr", "1e-4", "--preset", "paper"),
                   argv=["test"], progress=False)
    message = str(refused.value)
    assert message.startswith(f"--resume: {split_dir / 'last.pt'} was trained with other settings: ")
    for difference in ("--batch-size 4 (the run) vs 2 (now)", "--lr 5e-05 (the run) vs 0.0001 (now)",
                       "--proxy-max-disparity 32 (the run) vs 64 (now)", "(the run used --preset cpu)",
                       "may change only --iterations, --val-every, --threads, --workers, --device, --blend;"):
        assert difference in message, difference
    assert _digest(split_dir) == before  # refused runs change nothing, config.json included
    # a run from before a setting existed ran at its default: a resume may ask the default only
    contents = torch.load(split_dir / "last.pt", weights_only=True)
    del contents["metadata"]["recipe"]["zole"]["target_texture"]
    torch.save(contents, split_dir / "last.pt")
    with pytest.raises(UserError, match=r"--target-texture 0.0 \(the run\) vs 3.0 \(now\)"):
        train_zole(again("--resume", "--target-texture", "3"), argv=["test"], progress=False)
    _, second = train_zole(again("--resume", "--val-every", "3"), argv=["test"], progress=False)
    assert second.iteration == 4
    a, b = _weights(tmp_path / "straight" / "last.pt"), _weights(split_dir / "last.pt")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    logged = [json.loads(line)["iteration"] for line in open(split_dir / "log.jsonl")]
    validated = [json.loads(line)["iteration"] for line in open(split_dir / "validation.jsonl")]
    assert logged == [1, 2, 3, 4] and validated == [0, 1, 2, 3, 4]
    assert json.load(open(split_dir / "config.json"))["zole"]["val_every"] == 3
    assert sorted(os.listdir(split_dir)) == ["adapted.pt", "best.pt", "command.sh", "config.json",
                                             "last.pt", "log.jsonl", "validation.jsonl"]  # no lock, no .tmp


def test_overwrite_starts_the_folder_afresh(tiny_checkpoint, tiny_args, tmp_path):
    (tmp_path / "log.jsonl").write_text('{"iteration": 7, "loss": 1.0}\n')
    (tmp_path / "results.md").write_text("an old report")
    train_zole(_run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "1", "--val-every", "0",
                              "--overwrite")), argv=["test"], progress=False)
    assert [json.loads(line)["iteration"] for line in open(tmp_path / "log.jsonl")] == [1]
    assert not (tmp_path / "results.md").exists()


def test_a_huge_learning_rate_ends_in_the_divergence_message(tiny_checkpoint, tiny_args, tmp_path):
    # it used to end in "GraphLaplacian: fine contains NaN or inf"
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "4", "--lr", "1e6"))
    # which value turns NaN first depends on when the teacher's copy was taken (now at the
    # first iteration, before the step that blows the weights up): the weights here
    with pytest.raises(TrainingDiverged, match="^training diverged at iteration 1: the weights "
                                               "\\(in this iteration's optimizer step\\) became NaN or inf"):
        train_zole(run, argv=["test"], progress=False)
    assert not (tmp_path / "last.pt").exists()  # no checkpoint of the diverged weights


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    real = zole_train.weighted_l1_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        value = real(*args, **kwargs)
        return value * float("nan") if calls["n"] == 3 else value

    monkeypatch.setattr(zole_train, "weighted_l1_loss", poisoned)
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "5"))
    with pytest.raises(TrainingDiverged, match=f"^training diverged at iteration 2: the loss .* the "
                                               f"last good checkpoint, {tmp_path / 'last.pt'} "
                                               f"\\(iteration 2\\), is kept"):
        train_zole(run, argv=["test"], progress=False)
    saved = read_checkpoint(tmp_path / "last.pt")
    assert saved["training_state"]["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in saved["state_dict"].values())


def test_sigterm_saves_last_pt_and_exits_143(tiny_checkpoint, tiny_args, tmp_path, stop_with_sigterm):
    args = tiny_args(tiny_checkpoint, tmp_path, "--iterations", "100000", "--val-every", "0", "--no-report")
    tool = subprocess.Popen([sys.executable, os.path.join(ROOT, "tools", "train_zole.py"), *args],
                            env=dict(os.environ, OMP_NUM_THREADS="1"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    log = tmp_path / "log.jsonl"
    out, err = stop_with_sigterm(tool, lambda: log.exists() and log.read_text() != "")
    assert tool.returncode == 143, err[-2000:]
    done = read_checkpoint(tmp_path / "last.pt")["training_state"]["iteration"]
    assert done >= 1 and f"stopped at iteration {done}" in out
    assert not (tmp_path / "train.lock").exists()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one_on_the_same_global_batch(tiny_checkpoint, tiny_args, tmp_path):
    args = tiny_args(tiny_checkpoint, tmp_path / "one", "--iterations", "2", "--no-report")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, os.path.join(ROOT, "tools", "train_zole.py"), *args], check=True,
                   env=env, capture_output=True, timeout=300)
    args2 = tiny_args(tiny_checkpoint, tmp_path / "two", "--iterations", "2", "--no-report")
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
                           os.path.join(ROOT, "tools", "train_zole.py"), *args2],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    a, b = _weights(tmp_path / "one" / "last.pt"), _weights(tmp_path / "two" / "last.pt")
    for key in a:
        assert torch.allclose(a[key], b[key], rtol=1e-4, atol=1e-6), key
    assert not torch.equal(a["conv1.weight"], _weights(tiny_checkpoint)["conv1.weight"])


def test_cli_help_and_user_error(tmp_path):
    tool = os.path.join(ROOT, "tools", "train_zole.py")
    shown = subprocess.run([sys.executable, tool, "--help"], capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0 and "--graph-weight" in shown.stdout and "--synthetic-weight" in shown.stdout
    bad = subprocess.run([sys.executable, tool, "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("level", ["sgbm", "sgbm-scale"])
def test_sgbm_pseudo_level_runs_through_the_cli(tiny_checkpoint, tiny_args, tmp_path, monkeypatch,
                                                level):
    calls = []
    real = zole_train.sgbm_calibrated

    def spy(left, right, disparity, max_disparity, through_origin=False, matched=None):
        calls.append((tuple(disparity.shape), max_disparity, through_origin))
        return real(left, right, disparity, max_disparity, through_origin, matched)

    monkeypatch.setattr(zole_train, "sgbm_calibrated", spy)
    out = tmp_path / "sgbm"
    train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3", "--pseudo-level", level,
                              "--target-fraction", "0.5", "--proxy-max-disparity", "16")),
               argv=["test"], progress=False)
    assert calls and all(max_disparity == 16 for _, max_disparity, _ in calls)
    assert all(origin == (level == "sgbm-scale") for _, _, origin in calls)
    assert json.loads((out / "config.json").read_text())["zole"]["pseudo_level"] == level
    losses = [row["loss"] for row in map(json.loads, (out / "log.jsonl").read_text().splitlines())
              if "loss" in row]
    assert len(losses) == 3 and all(math.isfinite(loss) for loss in losses)


def test_sgbm_disagreement_checks_the_labels_of_a_run(tiny_checkpoint, tiny_args, tmp_path,
                                                      monkeypatch):
    calls, matchings = [], []
    real_check, real_match = zole_train.sgbm_checked, zole_train.sgbm_disparity

    def matching(left, right, max_disparity):
        matchings.append(max_disparity)
        return real_match(left, right, max_disparity)

    def check(fine, matched, threshold):
        calls.append((threshold, tuple(matched.shape) == tuple(fine.shape)))
        return real_check(fine, matched, threshold)

    monkeypatch.setattr(zole_train, "sgbm_checked", check)
    monkeypatch.setattr(zole_train, "sgbm_disparity", matching)
    out = tmp_path / "checked"
    train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3", "--pseudo-level", "sgbm",
                              "--sgbm-disagreement", "2", "--target-fraction", "0.5",
                              "--proxy-max-disparity", "16")), argv=["test"], progress=False)
    assert calls and all(call == (2.0, True) for call in calls)
    assert matchings == [16] * len(calls)  # StereoSGBM once a step: the line and the check share it
    assert json.loads((out / "config.json").read_text())["zole"]["sgbm_disagreement"] == 2.0
    losses = [row["loss"] for row in map(json.loads, (out / "log.jsonl").read_text().splitlines())
              if "loss" in row]
    assert len(losses) == 3 and all(math.isfinite(loss) for loss in losses)


def test_horizontal_texture_reads_grey_levels_per_pixel_of_horizontal_slope():
    # a horizontal grey ramp of 5 levels per pixel in every channel: |d/dx| = 5 inside
    ramp = torch.arange(40, dtype=torch.float32).mul(5.0).expand(1, 3, 30, 40)
    g = zole_train.horizontal_texture(ramp)
    assert g.shape == (1, 1, 30, 40)
    assert torch.allclose(g[..., 4:-4, 4:-4], torch.full((22, 32), 5.0))
    # a vertical ramp has no horizontal slope
    assert zole_train.horizontal_texture(ramp.transpose(2, 3)).abs().max() == 0


def test_texture_weights_move_the_weight_to_the_textured_pixels():
    torch.manual_seed(0)
    left = torch.full((2, 3, 32, 64), 128.0)
    left[0, :, :, 32:] = torch.rand(32, 32) * 255  # crop 0: flat left half, grain on the right
    labels = torch.zeros(2, 1, 32, 64)
    labels[0, :, :4] = float("nan")  # unlabelled rows do not count in the mean
    w = zole_train.texture_weights(left, labels, threshold=3.0)
    assert w.shape == (2, 1, 32, 64)
    labelled = torch.isfinite(labels[0])
    assert torch.isclose(w[0][labelled].mean(), torch.tensor(1.0), atol=1e-5)
    assert w[0, 0, :, :24].abs().max() == 0  # flat, beyond the 7 x 7 box's reach of the grain
    assert torch.allclose(w[0, 0, :, 40:], torch.full((32, 24), w[0, 0, 0, 40].item()))
    # the grain's 32 of the 64 columns carry the weight, with a few more where the 7 x 7 box
    # reaches into the flat half: 64 / 40 < w <= 64 / 32
    assert 1.6 < w[0, 0, 0, 40] <= 2.0
    assert torch.equal(w[1], torch.ones(1, 32, 64))  # a flat crop keeps weight 1


def test_target_texture_weights_the_target_l1_of_a_run(tiny_checkpoint, tiny_args, tmp_path,
                                                        monkeypatch):
    seen, thresholds = [], []
    real_l1, real_weights = zole_train.weighted_l1_loss, zole_train.texture_weights

    def l1(pred, target, weight):
        seen.append((tuple(weight.shape), tuple(pred.shape)))
        return real_l1(pred, target, weight)

    def weights(left, labels, threshold):
        thresholds.append(threshold)
        return real_weights(left, labels, threshold)

    monkeypatch.setattr(zole_train, "weighted_l1_loss", l1)
    monkeypatch.setattr(zole_train, "texture_weights", weights)
    out = tmp_path / "textured"
    train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3", "--target-texture", "3",
                              "--target-fraction", "0.5")), argv=["test"], progress=False)
    assert thresholds and all(t == 3.0 for t in thresholds)
    # a batch with target crops gets per-pixel weights, one with none the per-pair ones
    assert sum(w == p for w, p in seen) == len(thresholds)
    assert json.loads((out / "config.json").read_text())["zole"]["target_texture"] == 3.0
    losses = [row["loss"] for row in map(json.loads, (out / "log.jsonl").read_text().splitlines())
              if "loss" in row]
    assert len(losses) == 3 and all(math.isfinite(loss) for loss in losses)


def test_target_scale_trains_on_the_target_pairs_resized(tiny_checkpoint, tiny_args, tmp_path,
                                                         monkeypatch):
    # the target term sees crops of the pairs at 1.5 x 96 x 128 = 144 x 192, the synthetic
    # pairs stay as they are
    seen = []
    real = zole_train.pseudo_ground_truth

    def spy(model, left, right, *args, **kwargs):
        seen.append(tuple(left.shape[-2:]))
        return real(model, left, right, *args, **kwargs)

    monkeypatch.setattr(zole_train, "pseudo_ground_truth", spy)
    run = _run(tiny_args(tiny_checkpoint, tmp_path / "out", "--iterations", "2",
                         "--target-scale", "1.5", "--target-fraction", "0.5"))
    train, _, _ = zole_train._datasets(run)
    sizes = {(train[i]["domain"], train[i]["left"].shape[:2]) for i in range(len(train))}
    assert sizes == {("target", (64, 64)), ("synthetic", (64, 64))}
    inner = train.target.dataset.dataset  # RandomCrop(InMemoryCache(Rescale(phone)))
    assert inner[0]["left"].shape == (144, 192, 3)
    train_zole(run, argv=["test"], progress=False)
    assert seen and all(size == (64, 64) for size in seen)
    assert json.loads((tmp_path / "out" / "config.json").read_text())["zole"]["target_scale"] == 1.5


def test_synthetic_scale_trains_on_the_synthetic_pairs_resized(tiny_checkpoint, tiny_args, tmp_path):
    # the synthetic pairs are resized to 1.5 x 96 x 128 = 144 x 192 before the crops, their
    # disparity multiplied by 1.5; the target pairs stay as they are
    run = _run(tiny_args(tiny_checkpoint, tmp_path / "out", "--iterations", "1",
                         "--synthetic-scale", "1.5", "--target-fraction", "0.5"))
    train, _, _ = zole_train._datasets(run)
    sizes = {(train[i]["domain"], train[i]["left"].shape[:2]) for i in range(len(train))}
    assert sizes == {("target", (64, 64)), ("synthetic", (64, 64))}
    inner = train.synthetic.dataset.dataset.dataset  # RandomCrop(Augment(Cache(Rescale(...))))
    native = inner.dataset.dataset[0]
    assert inner[0]["left"].shape == (144, 192, 3) and native["left"].shape == (96, 128, 3)
    assert np.nanmax(inner[0]["disp"]) == pytest.approx(1.5 * np.nanmax(native["disp"]), rel=0.05)
    assert train.target.dataset.dataset[0]["left"].shape == (96, 128, 3)
    train_zole(run, argv=["test"], progress=False)
    assert json.loads((tmp_path / "out" / "config.json").read_text())["zole"]["synthetic_scale"] == 1.5


def _same_batch(a, b):
    assert a.keys() == b.keys()
    for key, value in a.items():
        if torch.is_tensor(value):
            torch.testing.assert_close(value, b[key], rtol=0, atol=0, equal_nan=True, msg=key)
        else:
            assert value == b[key], key


def test_workers_make_the_batches_the_training_process_would(tiny_checkpoint, tiny_args, tmp_path):
    run = _run(tiny_args(tiny_checkpoint, tmp_path))
    train, shuffle, _ = zole_train._datasets(run)
    here = BatchStream(train, 4, 0, shuffle=shuffle)
    train, shuffle, _ = zole_train._datasets(run)
    ahead = BatchStream(train, 4, 0, shuffle=shuffle, workers=2, end=8)
    # in order (the loop; 6 + 6 pairs, so the batches run over epochs), then asked out of
    # order (a resume) and to the end, where the workers stop
    for iteration in [0, 1, 2, 3, 4, 5, 3, 6, 7]:
        _same_batch(ahead.batch(iteration), here.make_batch(iteration))
    assert ahead._ahead is None
    _same_batch(ahead.batch(2), here.make_batch(2))  # asked again after the end: started anew
    ahead.close()
    assert ahead._ahead is None


def test_a_run_with_workers_is_the_run_without(tiny_checkpoint, tiny_args, tmp_path):
    weights = {}
    for workers in (0, 2):
        out = tmp_path / f"workers{workers}"
        train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3", "--workers", str(workers))),
                   argv=["test"], progress=False)
        weights[workers] = read_checkpoint(out / "last.pt")["state_dict"]
    for name, value in weights[0].items():
        assert torch.equal(value, weights[2][name]), name


@pytest.mark.parametrize("policy", ["fixed", "cosine"])
def test_the_learning_rate_policy_sets_each_logged_rate(tiny_checkpoint, tiny_args, tmp_path, policy):
    run = _run(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "4", "--lr", "1e-5",
                         "--lr-policy", policy))
    train_zole(run, argv=["test"], progress=False)
    rates = [json.loads(line)["lr"] for line in open(tmp_path / "log.jsonl")]
    # the log's iteration i ran at the policy's rate of step i - 1 (0-based steps 0..3 of 4)
    expected = {"fixed": [1e-5] * 4,
                "cosine": [1e-5 * (1 + math.cos(math.pi * step / 4)) / 2 for step in range(4)]}[policy]
    assert rates == pytest.approx(expected)
