"""zole.experiments.premise and tools/check_premise.py: constructed predictors whose answers are known, the
per-bin ratio on a known map, the drift test on a tiny DispNetC, and the tool's outputs."""
import copy
import json
import math
import runpy
from pathlib import Path

import numpy as np
import pytest
import torch

from zole.cli import run_cli
from zole.data.sample import DOMAIN_SYNTHETIC, make_sample
from zole.models import build_model
from zole.experiments.premise import bin_edges, binned_ratio, drift_test, self_train, zoom_premise

SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "check_premise.py"


def _coded_pairs(count=3, height=16, width=24, seed=0):
    """Pairs whose left image carries the true disparity in its blue channel (NaN -> 0), so a
    fake predictor can answer any fraction of the truth."""
    rng = np.random.default_rng(seed)
    samples = []
    for index in range(count):
        truth = rng.integers(2, 60, (height, width)).astype(np.float32)
        truth[rng.random((height, width)) < 0.1] = np.nan
        left = np.zeros((height, width, 3), np.uint8)
        left[..., 0] = np.nan_to_num(truth).astype(np.uint8)
        samples.append(make_sample(left, left.copy(), truth, f"coded/{index}", DOMAIN_SYNTHETIC))
    return samples


def _fraction_of_truth(fraction_at):
    """predictor_at(r): the truth coded in the left image times ``fraction_at(r)``."""
    asked = []

    def predictor_at(zoom):
        asked.append(zoom)
        return lambda left, right: left[:, :1].clone() * fraction_at(zoom)

    return predictor_at, asked


def test_a_zoomed_prediction_equal_to_the_truth_is_closer_everywhere():
    pairs = _coded_pairs()
    predictor_at, asked = _fraction_of_truth(lambda zoom: 0.5 if zoom == 1.0 else 1.0)
    result = zoom_premise(predictor_at, pairs, zooms=(1.5, 2.0), bins=4)
    truth = np.concatenate([p["disp"].ravel() for p in pairs])
    truth = truth[np.isfinite(truth)]
    assert asked == [1.0, 1.5, 2.0]
    assert result.pairs == 3 and result.valid_pixels == truth.size
    assert result.mean_truth == pytest.approx(truth.mean())
    assert result.s.epe == pytest.approx(0.5 * truth.mean())
    assert result.s.three_px == pytest.approx(np.mean(0.5 * truth > 3))
    assert result.s.bin_ratio == pytest.approx((0.5,) * 4)
    edges = np.asarray(result.bin_edges)
    for k in range(4):
        inside = (truth >= edges[k]) & ((truth < edges[k + 1]) if k < 3 else (truth <= edges[4]))
        assert result.s.bin_epe[k] == pytest.approx(0.5 * truth[inside].mean())
        assert result.s.bin_three_px[k] == pytest.approx(np.mean(0.5 * truth[inside] > 3))
    far = truth >= edges[-1] / 10
    assert 0 < far.sum() < truth.size
    assert result.s.three_px_far == pytest.approx(np.mean(0.5 * truth[far] > 3))
    assert [c.zoom for c in result.zooms] == [1.5, 2.0]
    for comparison in result.zooms:
        assert comparison.closer == 1.0 and comparison.towards == 1.0 and comparison.pushed == 1.0
        assert comparison.mean_shift == pytest.approx(0.5 * truth.mean())
        assert comparison.d.epe == 0.0 and comparison.d.three_px == 0.0
        assert comparison.d.bin_ratio == pytest.approx((1.0,) * 4)
        assert comparison.holds
        assert comparison.d.pair_level_median == 0.0 and comparison.level_closer == 1.0
    assert result.s.pair_level_median == pytest.approx(math.log(2))
    assert result.s.pair_level_mean == pytest.approx(math.log(2))
    assert sum(result.bin_pixels) == np.sum(truth <= np.percentile(truth, 99))


def test_a_zoomed_prediction_biased_below_the_plain_one_is_never_closer():
    pairs = _coded_pairs(seed=1)
    predictor_at, _ = _fraction_of_truth(lambda zoom: 0.5 if zoom == 1.0 else 0.4)
    (comparison,) = zoom_premise(predictor_at, pairs, zooms=(1.5,)).zooms
    assert comparison.closer == 0.0 and comparison.towards == 0.0
    assert comparison.mean_shift < 0 and not comparison.holds
    assert comparison.d.bin_ratio == pytest.approx((0.4,) * 8)
    assert comparison.d.pair_level_mean == pytest.approx(math.log(2.5)) and comparison.level_closer == 0.0


def test_the_per_pair_level_counts_pairs_not_pixels():
    # S is 0.8 of the truth on every pair; D is exact on the first pair, half the truth on the
    # second and twice it on the third: its pixels are closer on one pair, its level off by
    # log 2 on two.
    pairs = _coded_pairs(count=3)
    factors = {1.0: [0.8] * 3, 1.5: [1.0, 0.5, 2.0]}

    def predictor_at(zoom):
        calls = iter(factors[zoom])
        return lambda left, right: left[:, :1].clone() * next(calls)

    result = zoom_premise(predictor_at, pairs, zooms=(1.5,), batch_size=1)
    (comparison,) = result.zooms
    assert result.s.pair_level_median == pytest.approx(math.log(1.25))
    assert comparison.d.pair_level_median == pytest.approx(math.log(2))
    assert comparison.d.pair_level_mean == pytest.approx(2 * math.log(2) / 3)
    assert comparison.level_closer == pytest.approx(1 / 3)


def test_pixels_within_the_tolerance_are_not_pushed():
    pairs = _coded_pairs(seed=2)
    predictor_at, _ = _fraction_of_truth(lambda zoom: 1.0 if zoom == 1.0 else 1.001)
    (comparison,) = zoom_premise(predictor_at, pairs, zooms=(1.2,), tolerance=0.1).zooms
    assert comparison.pushed == 0.0 and math.isnan(comparison.towards)
    assert comparison.closer == 0.0  # S is exact: D cannot be closer


def test_zoom_premise_refuses_a_dataset_without_ground_truth():
    pairs = [dict(p, disp=None) for p in _coded_pairs()]
    predictor_at, _ = _fraction_of_truth(lambda zoom: 1.0)
    with pytest.raises(ValueError, match="ground truth"):
        zoom_premise(predictor_at, pairs)


def test_binned_ratio_on_a_known_map():
    truth = np.array([[0, 1, 2, 3], [4, 5, 6, 7]], np.float32)
    pred = np.where(truth < 4, 2 * truth, 3 * truth)
    ratio, counts = binned_ratio(pred, truth, np.array([0.0, 4.0, 8.0, 12.0]))
    assert ratio[:2] == pytest.approx([2.0, 3.0]) and math.isnan(ratio[2])
    assert counts.tolist() == [4, 4, 0]
    # NaN truth and values beyond the last edge are in no bin; the last edge is inside.
    truth = np.array([1.0, np.nan, 9.0, 8.0])
    ratio, counts = binned_ratio(np.array([5.0, 100.0, 100.0, 4.0]), truth, np.array([0.0, 4.0, 8.0]))
    assert counts.tolist() == [1, 1] and ratio == pytest.approx([5.0, 0.5])


def test_bin_edges_span_the_truth_up_to_the_percentile():
    truth = np.append(np.linspace(10.0, 50.0, 1001), np.nan)
    assert bin_edges(truth, 4, 100.0) == pytest.approx([10, 20, 30, 40, 50])
    assert bin_edges(truth, 2, 50.0) == pytest.approx([10, 20, 30])
    for bins, percentile in ((0, 99.0), (8, 0.0), (8, 101.0)):
        with pytest.raises(ValueError):
            bin_edges(truth, bins, percentile)


@pytest.fixture(scope="module")
def tiny_pairs():
    rng = np.random.default_rng(0)
    pairs = []
    for index in range(2):
        left = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
        right = np.roll(left, -4, axis=1)
        pairs.append(make_sample(left, right, np.full((64, 128), 4.0, np.float32),
                                 f"tiny/{index}", DOMAIN_SYNTHETIC))
    return pairs


@pytest.fixture()
def tiny_model():
    torch.manual_seed(0)
    return build_model("DispNetC", 0.125).eval()


def test_self_train_runs_the_requested_iterations(tiny_model, tiny_pairs):
    before = [p.detach().clone() for p in tiny_model.parameters()]
    losses = self_train(tiny_model, tiny_pairs, 1.5, iterations=3, batch_size=2, crop=(64, 64),
                        lr=1e-3)
    assert len(losses) == 3 and all(math.isfinite(v) and v >= 0 for v in losses)
    assert any(not torch.equal(a, b) for a, b in zip(before, tiny_model.parameters()))
    assert not tiny_model.training


def test_drift_test_without_learning_rate_keeps_the_mean(tiny_model, tiny_pairs):
    state = {k: v.clone() for k, v in tiny_model.state_dict().items()}
    frozen = drift_test(tiny_model, tiny_pairs, zooms=(1.0, 2.0), iterations=2, batch_size=1,
                        crop=(64, 128), lr=0.0)
    moving = drift_test(tiny_model, tiny_pairs, zooms=(2.0,), iterations=2, batch_size=1,
                        crop=(64, 128), lr=1e-2)
    for result in frozen:
        assert result.iterations == 2
        assert result.mean_after == result.mean_before and result.ratio == 1.0
        assert result.epe_after == result.epe_before
    (result,) = moving
    values = (result.mean_before, result.mean_after, result.ratio, result.epe_before,
              result.epe_after, result.loss_first, result.loss_last)
    assert all(math.isfinite(v) for v in values)
    assert result.mean_after != result.mean_before
    assert all(torch.equal(v, state[k]) for k, v in tiny_model.state_dict().items())


def test_self_training_with_fixed_d_weights_differs_after_the_first_step(tiny_model, tiny_pairs):
    # D's weights fixed at the start (teacher_every 10 > 3 iterations) or the current ones:
    # the first step is the same (both are the start weights), the later ones are not
    kwargs = dict(iterations=3, batch_size=1, crop=(64, 64), lr=1e-2)
    fixed = self_train(copy.deepcopy(tiny_model), tiny_pairs, 1.5, teacher_every=10, **kwargs)
    current = self_train(copy.deepcopy(tiny_model), tiny_pairs, 1.5, teacher_every=1, **kwargs)
    assert fixed[0] == current[0]
    assert fixed[1:] != current[1:]


def test_self_train_refuses_a_crop_the_network_cannot_take(tiny_model, tiny_pairs):
    for crop in ((64, 100), (128, 128)):
        with pytest.raises(ValueError, match="crop"):
            self_train(tiny_model, tiny_pairs, 1.5, iterations=1, crop=crop)


def _main():
    return runpy.run_path(str(SCRIPT), run_name="check_premise")["main"]


def test_tool_checks_both_embedded_domains(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_cli(_main(), ["--checkpoint", tiny_checkpoint, "--pairs", "2", "--image-size", "64",
                          "128", "--zooms", "1.5", "--drift-iterations", "2",
                          "--drift-batch-size", "1", "--drift-crop", "64", "64", "--bins", "3",
                          "--output", str(tmp_path), "--no-progress", "--threads", "1"])
    assert exit_info.value.code == 0
    report = json.loads((tmp_path / "premise.json").read_text())
    assert [d["dataset"] for d in report["datasets"]] == ["phone", "synthetic-80"]
    for entry in report["datasets"]:
        assert entry["pairs"] == 2
        (zoom,) = entry["premise"]["zooms"]
        assert zoom["zoom"] == 1.5 and 0.0 <= zoom["closer"] <= 1.0
        assert zoom["holds"] == (zoom["closer"] > 0.5 and zoom["towards"] > 0.5)
        assert len(zoom["d"]["bin_ratio"]) == 3 and len(entry["premise"]["bin_edges"]) == 4
        assert 0.0 <= zoom["level_closer"] <= 1.0
        level = zoom["d"]["pair_level_mean"]  # None: inf, a pair with no positive mean
        assert level is None or level >= 0.0
        assert [(d["teacher_every"], d["zoom"]) for d in entry["drift"]] == [
            (1, 1.0), (1, 1.5), (0, 1.0), (0, 1.5)]  # Algorithm 1 as printed, the default
        assert all(d["iterations"] == 2 and d["mean_after"] is not None for d in entry["drift"])
    table = (tmp_path / "premise.md").read_text()
    assert table.count("### Premise check") == 2 and "| D (r = 1.5) |" in table
    assert "1 (control)" in table
    assert table.count("Each pair's level") == 2 and "pairs whose level D has closer" in table
    assert json.loads((tmp_path / "config.json").read_text())["drift_iterations"] == 2
    assert (tmp_path / "command.sh").is_file()
    assert "push towards GT" in capsys.readouterr().out


@pytest.mark.parametrize("flags, message", [(["--zooms", "0"], "--zooms"),
                                            (["--drift-crop", "100", "64"], "--drift-crop"),
                                            (["--dataset", "kitti-object", "--root", "."],
                                             "no ground truth")])
def test_tool_reports_bad_input_in_one_line(flags, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_cli(_main(), flags + ["--output", str(tmp_path)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
