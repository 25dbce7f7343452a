"""The before/after report of tools/train_zole.py: built from the run's numbers."""
import argparse
import json

import pytest

from zole.cli import add_dataclass_arguments
from zole.experiments import zole_report
from zole.experiments.zole_report import (SGBM, START, TRUTH, adaptation_report, best_iteration,
                                          ground_truth_photometric, train_and_report, row_labels,
                                          with_changes)
from zole.training.zole_train import ZoleRun, resolve_run


def _fake_results():
    target = {START: {"pairs": 24, "psnr": 20.0, "ssim": 0.80, "epe": 2.0, "3px": 0.20},
              "ZOLE best.pt": {"pairs": 24, "psnr": 21.5, "ssim": 0.85, "epe": 1.5, "3px": 0.15},
              "ZOLE last.pt": {"pairs": 24, "psnr": 19.0, "ssim": 0.78, "epe": 2.2, "3px": 0.25},
              SGBM: {"pairs": 24, "psnr": 18.0, "ssim": 0.70, "epe": 3.0, "3px": 0.30},
              TRUTH: {"pairs": 24, "psnr": 22.5, "ssim": 0.90}}
    source = {START: {"pairs": 24, "epe": 1.0, "3px": 0.10},
              "ZOLE best.pt": {"pairs": 24, "epe": 1.02, "3px": 0.104},
              "ZOLE last.pt": {"pairs": 24, "epe": 1.2, "3px": 0.12}}
    return ("target test (phone)", target), ("synthetic test (synthetic-80)", source)


def test_with_changes_are_relative_to_the_start():
    rows = with_changes(_fake_results()[0][1])
    assert rows[START]["3px_rel"] == 0 and rows[START]["psnr_db"] == 0
    assert rows["ZOLE best.pt"]["3px_rel"] == pytest.approx(-0.25)
    assert rows["ZOLE best.pt"]["psnr_db"] == pytest.approx(1.5)
    assert rows["ZOLE last.pt"]["epe_rel"] == pytest.approx(0.1)
    assert rows[SGBM]["3px_rel"] == pytest.approx(0.5) and rows[SGBM]["psnr_db"] == pytest.approx(-2.0)


def test_report_tables_come_from_the_numbers():
    target, source = _fake_results()
    text, summary = adaptation_report(target, source, "zole", best_iteration=120, iterations=360,
                                      fed="networks fed at 427x427", sgbm="SGBM at 320x320")
    lines = text.splitlines()
    row = lambda name: next(line for line in lines if line.startswith(f"| {name} |"))  # noqa: E731
    head = next(line for line in lines if line.startswith("| model | PSNR"))
    assert head.endswith("| 3-px error vs start | PSNR vs start |")
    assert row(START).endswith("| 20.00% | - | - |")
    assert "| 21.500 | 0.8500 | 1.500 | 15.00% | -25.0% | +1.50 dB |" in row("ZOLE best.pt")
    assert row("ZOLE last.pt").endswith("| 25.00% | +25.0% | -1.00 dB |")
    assert row(SGBM).endswith("| 30.00% | +50.0% | -2.00 dB |")
    assert row(TRUTH).endswith("| 22.500 | 0.9000 | - | - | - | +2.50 dB |")
    assert (f"- {TRUTH}: +2.50 dB over the start" in text
            and "ZOLE best.pt gains +1.50 dB of them" in text)
    assert "### target test (phone), 24 pairs; networks fed at 427x427; SGBM at 320x320" in text
    assert "### synthetic test (synthetic-80), 24 pairs; networks fed at 427x427\n" in text
    # the source split: EPE and 3-px error with their relative change, no SGBM row
    source_rows = [line for line in lines[lines.index(next(l for l in lines if l.startswith("### synthetic"))):]
                   if line.startswith("| ZOLE")]
    assert source_rows[0].endswith("| 1.020 | 10.40% | +2.0% | +4.0% |")
    assert source_rows[1].endswith("| 1.200 | 12.00% | +20.0% | +20.0% |")
    assert "best.pt is not the start" in text and "iteration 120 of 360" in text
    assert summary["best_is_start"] is False
    assert summary["source_within_tolerance"] == {"best": True, "last": False}  # +4% vs +20%
    assert summary["target"]["rows"][SGBM]["3px_rel"] == pytest.approx(0.5)
    assert json.loads(json.dumps(summary)) == summary  # results.json


def test_report_says_when_best_is_the_start():
    target, source = _fake_results()
    text, summary = adaptation_report(target, source, "zole", best_iteration=0, iterations=360)
    assert summary["best_is_start"] is True and "best.pt is the start" in text
    history = [{"iteration": 0, "best": True}, {"iteration": 60, "best": False},
               {"iteration": 120, "best": True}, {"iteration": 180, "best": False}]
    assert best_iteration(history) == 120 and best_iteration(history[:2]) == 0
    assert row_labels("zole-s")["best"] == "ZOLE-S best.pt"


def test_report_judges_the_adapted_row_where_there_is_one():
    target, source = _fake_results()
    target[1]["ZOLE adapted.pt"] = {"pairs": 24, "psnr": 21.0, "ssim": 0.84, "epe": 1.6, "3px": 0.16}
    source[1]["ZOLE adapted.pt"] = {"pairs": 24, "epe": 1.01, "3px": 0.103}
    text, summary = adaptation_report(target, source, "zole", best_iteration=120, iterations=360)
    assert summary["source_within_tolerance"] == {"best": True, "last": False, "adapted": True}
    assert "- source domain, ZOLE adapted.pt: 3-px error +3.0% vs the start (within" in text
    assert "ZOLE adapted.pt gains +1.00 dB of them" in text  # the model handed on
    assert row_labels("zole")["adapted"] == "ZOLE adapted.pt"


def test_train_and_report_writes_the_table_of_this_run(tiny_checkpoint, tiny_args, tmp_path, monkeypatch):
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, ZoleRun)
    run = resolve_run(parser.parse_args(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2")))
    evaluated = []
    real = zole_report.evaluate

    def recording(predict, dataset, ground_truth=None, **kwargs):
        metrics = real(predict, dataset, ground_truth, **kwargs)
        evaluated.append(metrics)
        return metrics

    monkeypatch.setattr(zole_report, "evaluate", recording)
    assert train_and_report(run, ["test"]) == 0
    text = (tmp_path / "results.md").read_text()
    summary = json.loads((tmp_path / "results.json").read_text())
    assert len(evaluated) == 7  # 4 rows on the target split, 3 on the source split
    labels = row_labels("zole")
    target = summary["target"]["rows"]
    assert list(target) == [labels["start"], labels["best"], labels["last"], SGBM, TRUTH]
    assert list(summary["source"]["rows"]) == [labels["start"], labels["best"], labels["last"]]
    for name, metrics in zip(target, evaluated[:4]):  # the table holds the evaluated numbers
        assert target[name]["3px"] == pytest.approx(metrics["3px"])
        assert f"| {name} |" in text
    assert target[SGBM]["3px"] != target[labels["start"]]["3px"]
    assert target[TRUTH]["psnr"] > 0 and "3px" not in target[TRUTH]
    assert "networks fed at 171x128" in text  # 4/3 x 128x96
    assert (tmp_path / "comparison.png").is_file()


def test_a_blended_run_reports_its_adapted_pt(tiny_checkpoint, tiny_args, tmp_path):
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, ZoleRun)
    run = resolve_run(parser.parse_args(tiny_args(tiny_checkpoint, tmp_path, "--iterations", "2",
                                                  "--blend", "0.5")))
    assert train_and_report(run, ["test"]) == 0
    summary = json.loads((tmp_path / "results.json").read_text())
    labels = row_labels("zole")
    assert list(summary["target"]["rows"]) == [labels["start"], labels["best"], labels["last"],
                                               labels["adapted"], SGBM, TRUTH]
    assert list(summary["source"]["rows"]) == [labels["start"], labels["best"], labels["last"],
                                               labels["adapted"]]
    assert set(summary["source_within_tolerance"]) == {"best", "last", "adapted"}


def test_ground_truth_photometric_scores_the_true_disparity():
    """A left view that is the right one moved 3 px (and the right one noisy): the truth scores as evaluate
    scores a predictor that returns it, higher than a disparity off by one; NaN is filled."""
    import numpy as np
    import torch
    from zole.data.sample import DOMAIN_TARGET, make_sample
    from zole.evaluation import evaluate

    rng = np.random.default_rng(0)
    pairs, truths = [], []
    for _ in range(2):
        scene = rng.uniform(0, 255, (32, 40, 3))
        left = np.rint(scene[:, :36]).astype(np.uint8)  # left(x) = right(x - 3)
        right = np.rint(np.clip(scene[:, 3:39] + rng.normal(0, 2.0, (32, 36, 3)), 0, 255)).astype(np.uint8)
        pairs.append(make_sample(left, right, None, f"pair{len(pairs)}", DOMAIN_TARGET))
        truth = np.full((32, 36), 3.0, np.float32)
        truth[5, 10:14] = np.nan  # filled with the row's background, 3
        truths.append(truth)
    scores = ground_truth_photometric(pairs, truths)
    constant = lambda d: (lambda left, right: torch.full((left.shape[0], 1) + left.shape[2:], d))  # noqa: E731
    assert scores["pairs"] == 2
    assert scores["psnr"] == pytest.approx(evaluate(constant(3.0), pairs)["psnr"])
    assert scores["ssim"] == pytest.approx(evaluate(constant(3.0), pairs)["ssim"])
    assert scores["psnr"] > evaluate(constant(2.0), pairs)["psnr"] + 10
