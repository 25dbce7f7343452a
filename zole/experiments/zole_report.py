"""After Algorithm 1: the before/after tables, the validation curve and the disparity strip.

``train_and_report`` trains, then evaluates on the test splits, every number from this run:

- target test split (``--val``'s test pairs): the shipped (or ``--checkpoint``) model the run
  started from, ``best.pt`` (the best validation PSNR; it may be the start itself), ``last.pt``,
  ``adapted.pt`` where ``--blend`` < 1 (best.pt blended with the start) and OpenCV's
  StereoSGBM, with PSNR / SSIM of the synthesised left image (the paper's criterion) and
  EPE / 3-px error from the hidden ground truth (evaluation only), plus each row's 3-px error
  change relative to the start and its PSNR change in dB, and the PSNR / SSIM
  that the true disparity itself gets (``ground_truth_photometric``): the phone pairs' two
  cameras differ in exposure, colour, noise and focus, so even the truth synthesises the left
  view imperfectly, and a matcher that fits the pixel values (StereoSGBM) can score above it;
- source test split (``--synthetic``'s test pairs): EPE / 3-px error of the three models and
  their change relative to the start (the adaptation should leave the source domain no more
  than ``SOURCE_TOLERANCE`` = 5% relatively worse).

The networks are fed at ``--test-scale`` times the pairs' size, as in validation; StereoSGBM
matches the pairs at their own size over ``--proxy-max-disparity`` pixels. ``adaptation_report``
builds the tables from the numbers alone, so a test can check it on a made-up result set.
"""
from __future__ import annotations

import math
import os
from typing import Dict, Optional, Sequence

import torch

from zole.baselines import baseline_predictor, fill_background
from zole.checkpoint import load_checkpoint
from zole.data import InMemoryCache, collate_stereo
from zole.data.factory import make_dataset, make_ground_truth
from zole.evaluation import evaluate, model_predictor
from zole.metrics import photometric_metrics
from zole.report import markdown_table, plot_validation_curve, save_comparison_strip, write_json

from zole.training.zole_train import ADAPTED, ZoleRun, num_test_pairs, train_zole

MODE_NAMES = {"zole": "ZOLE", "zole-s": "ZOLE-S", "dispnetc-80": "DispNetC-80", "tonioni": "Tonioni-style"}
START = "shipped model (start)"
SGBM = "StereoSGBM (OpenCV)"
TRUTH = "ground truth disparity"
# The source-domain goal: the adapted model's synthetic 3-px error at most 5% (relative) worse.
SOURCE_TOLERANCE = 0.05
TARGET_COLUMNS = ("psnr", "ssim", "epe", "3px")
SOURCE_COLUMNS = ("epe", "3px")


def row_labels(mode: str) -> Dict[str, str]:
    """The table's row names: start, best, last, adapted (best.pt blended with the start, a row
    only where --blend < 1), sgbm and truth (the true disparity)."""
    name = MODE_NAMES.get(mode, mode)
    return {"start": START, "best": f"{name} best.pt", "last": f"{name} last.pt",
            "adapted": f"{name} {ADAPTED}", "sgbm": SGBM, "truth": TRUTH}


def test_sets(run: ZoleRun):
    """(name, dataset, ground truth, metrics) of the target and synthetic test splits, cached:
    every model reads the same pairs, rendered once. ``--num-test`` pairs of each (default
    ``--num-val``'s count; None: the whole split)."""
    sets = []
    count = num_test_pairs(run)
    target = InMemoryCache(make_dataset(run.val, "test", run.val_root, count, run.image_size,
                                        run.seed, hide_ground_truth=True))
    gt = make_ground_truth(run.val, make_dataset(run.val, "test", run.val_root, count,
                                                 run.image_size, run.seed), "test", count,
                           run.image_size, run.seed)
    gt = None if gt is None else [gt[i] for i in range(len(target))]
    sets.append((f"target test ({run.val})", target, gt, TARGET_COLUMNS))
    synthetic = InMemoryCache(make_dataset(run.synthetic, "test", run.synthetic_root, count,
                                           run.image_size, run.seed))
    sets.append((f"synthetic test ({run.synthetic})", synthetic, None, SOURCE_COLUMNS))
    return sets


def ground_truth_photometric(dataset, ground_truth) -> Dict[str, float]:
    """Mean PSNR / SSIM of the left views synthesised from the right views and the TRUE
    disparities (``ground_truth[i]``, H x W, NaN invalid: filled with the background value of
    its row, ``fill_background``, as StereoSGBM's map is), as ``evaluate`` averages them."""
    psnrs, ssims = [], []
    for i in range(len(dataset)):
        batch = collate_stereo([dataset[i]])
        truth = torch.from_numpy(fill_background(ground_truth[i]))[None, None]
        photo = photometric_metrics(batch["left"], batch["right"], truth)
        psnrs.append(photo["psnr"])
        ssims.append(photo["ssim"])
    n = len(dataset)
    return {"pairs": n, "psnr": sum(psnrs) / n if n else math.nan, "ssim": sum(ssims) / n if n else math.nan}


def relative_change(value: Optional[float], start: Optional[float]) -> Optional[float]:
    """(value - start) / start; None where either is missing or start is 0."""
    if value is None or start is None or not math.isfinite(value) or not math.isfinite(start) or start == 0:
        return None
    return (value - start) / start


def with_changes(rows: Dict[str, Dict[str, float]], start: str = START) -> Dict[str, Dict[str, float]]:
    """Each row plus its change from row ``start``: ``epe_rel`` and ``3px_rel`` relative
    ((x - x_start) / x_start), ``psnr_db`` in dB (x - x_start)."""
    base = rows[start]
    out = {}
    for name, metrics in rows.items():
        row = dict(metrics)
        for key in ("epe", "3px"):
            change = relative_change(metrics.get(key), base.get(key))
            if change is not None:
                row[key + "_rel"] = change
        if metrics.get("psnr") is not None and base.get("psnr") is not None:
            row["psnr_db"] = metrics["psnr"] - base["psnr"]
        out[name] = row
    return out


def _signed(value: Optional[float], kind: str) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    if kind == "db":
        return f"{value:+.2f} dB"
    return f"{100 * value:+.1f}%"


def _change_table(rows: Dict[str, Dict[str, float]], columns: Sequence[str],
                  changes: Sequence[tuple], start: str) -> str:
    """markdown_table of ``columns`` with one more column per (key, title, kind) of ``changes``;
    the start row shows "-" there."""
    lines = markdown_table(rows, columns).split("\n")
    lines[0] += "".join(f" {title} |" for _, title, _ in changes)
    lines[1] += "---|" * len(changes)
    for i, (name, row) in enumerate(rows.items(), start=2):
        lines[i] += "".join(f" {'-' if name == start else _signed(row.get(key), kind)} |"
                            for key, _, kind in changes)
    return "\n".join(lines)


def adaptation_report(target: tuple, source: tuple, mode: str, best_iteration: Optional[int],
                      iterations: int, fed: str = "", sgbm: str = "") -> tuple:
    """(markdown, summary) of a run's before/after numbers.

    ``target``, ``source``: (split name, {row label: metrics}) with the rows of
    ``row_labels(mode)`` (the source split without StereoSGBM); metrics as ``evaluate`` gives
    them (``pairs``, ``psnr``, ``ssim``, ``epe``, ``3px``). ``best_iteration``: the validation
    that wrote best.pt (0: the start). ``summary`` holds every table row with its changes and
    the verdicts, for results.json. ``fed``: how the networks saw the pairs, ``sgbm``: how
    StereoSGBM did (both for the headings).
    """
    labels = row_labels(mode)
    target_name, target_rows = target
    source_name, source_rows = source
    target_rows = with_changes(target_rows, labels["start"])
    source_rows = with_changes(source_rows, labels["start"])

    def heading(name, rows, *notes):
        count = next(iter(rows.values())).get("pairs", "?")
        return f"### {name}, {count} pairs" + "".join(f"; {note}" for note in notes if note)

    text = [heading(target_name, target_rows, fed, sgbm), "",
            _change_table(target_rows, TARGET_COLUMNS,
                          (("3px_rel", "3-px error vs start", "rel"), ("psnr_db", "PSNR vs start", "db")),
                          labels["start"]), "",
            heading(source_name, source_rows, fed), "",
            _change_table(source_rows, SOURCE_COLUMNS,
                          (("epe_rel", "EPE vs start", "rel"), ("3px_rel", "3-px error vs start", "rel")),
                          labels["start"]), ""]
    best_is_start = best_iteration == 0
    if best_iteration is None:
        text.append("- best.pt: no validation recorded.")
    elif best_is_start:
        text.append(f"- best.pt is the start: no validation in {iterations} iterations beat the "
                    f"starting model's validation PSNR, so best.pt holds the starting weights.")
    else:
        text.append(f"- best.pt is not the start: it is the model of iteration {best_iteration} "
                    f"of {iterations}.")
    handed_on = labels["adapted"] if labels["adapted"] in target_rows else labels["best"]
    truth = target_rows.get(labels["truth"])
    if truth is not None and truth.get("psnr_db") is not None:
        gain = target_rows[handed_on].get("psnr_db")
        share = (f"; {handed_on} gains {gain:+.2f} dB of them" if gain is not None else "")
        text.append(f"- {labels['truth']}: {truth['psnr_db']:+.2f} dB over the start, the PSNR "
                    f"gain of a model that matched exactly (the two cameras differ, so even the "
                    f"truth does not reproduce the left view){share}. A row above the truth fits "
                    f"pixel values where its disparity is wrong.")
    verdicts = {}
    for which in ("best", "last", "adapted"):
        if labels[which] not in source_rows:
            continue
        change = source_rows[labels[which]].get("3px_rel")
        verdicts[which] = None if change is None else change <= SOURCE_TOLERANCE
        if change is not None:
            text.append(f"- source domain, {labels[which]}: 3-px error {_signed(change, 'rel')} vs the "
                        f"start ({'within' if verdicts[which] else 'beyond'} the goal of at most "
                        f"{100 * SOURCE_TOLERANCE:.0f}% worse).")
    summary = {"target": {"name": target_name, "rows": target_rows},
               "source": {"name": source_name, "rows": source_rows},
               "best_iteration": best_iteration, "best_is_start": best_is_start,
               "source_within_tolerance": verdicts, "source_tolerance": SOURCE_TOLERANCE}
    return "\n".join(text), summary


def best_iteration(history: Sequence[dict]) -> Optional[int]:
    """The iteration of the last validation that improved the best PSNR (that wrote best.pt)."""
    improved = [row["iteration"] for row in history if row.get("best")]
    return improved[-1] if improved else None


def train_and_report(run: ZoleRun, argv, report: bool = True) -> int:
    model, result = train_zole(run, argv=argv)
    if int(os.environ.get("RANK", "0")) != 0:  # rank 0 validates, writes and reports
        return 0
    if result.stopped_early:
        print(f"stopped at iteration {result.iteration}: {run.out}/last.pt saved; continue with --resume")
        return result.exit_code  # 130 after Ctrl-C, 143 after SIGTERM
    if result.best_metric is None:
        print(f"finished {result.iteration} iterations (no validation) -> {run.out}/last.pt")
    else:
        print(f"finished {result.iteration} iterations; best validation PSNR {result.best_metric:.3f} dB "
              f"-> {run.out}/best.pt")
    if result.history:
        plot_validation_curve(result.history, os.path.join(run.out, "validation_psnr.png"),
                              title=f"{run.zole.mode}: validation PSNR (cf. the paper's Fig. 5)")
    if not report:
        return 0
    labels = row_labels(run.zole.mode)
    nets = {labels["start"]: load_checkpoint(run.checkpoint),
            labels["best"]: load_checkpoint(os.path.join(run.out, "best.pt")),
            labels["last"]: load_checkpoint(os.path.join(run.out, "last.pt"))}
    if run.zole.blend != 1:
        nets[labels["adapted"]] = load_checkpoint(os.path.join(run.out, ADAPTED))
    scale = run.zole.test_scale
    predictors = {name: model_predictor(net, scale=scale) for name, net in nets.items()}
    (target_name, target, target_gt, _), (source_name, source, _, _) = test_sets(run)
    target_rows = {name: evaluate(predict, target, target_gt) for name, predict in predictors.items()}
    target_rows[labels["sgbm"]] = evaluate(
        baseline_predictor("sgbm", max_disparity=run.proxy_max_disparity), target, target_gt)
    if target_gt is not None:
        target_rows[labels["truth"]] = ground_truth_photometric(target, target_gt)
    source_rows = {name: evaluate(predict, source) for name, predict in predictors.items()}
    height, width = target[0]["left"].shape[:2]
    fed = f"networks fed at {round(scale * width)}x{round(scale * height)} ({scale:.4g} x {width}x{height})"
    sgbm = f"StereoSGBM at {width}x{height}, {run.proxy_max_disparity} px search"
    text, summary = adaptation_report((target_name, target_rows), (source_name, source_rows),
                                      run.zole.mode, best_iteration(result.history),
                                      result.iteration, fed, sgbm)
    print("\n" + text + "\n")
    with open(os.path.join(run.out, "results.md"), "w") as fh:
        fh.write(text + "\n")
    write_json(os.path.join(run.out, "results.json"), summary)
    # left / before / after for a few validation pairs, fed as in validation
    val = make_dataset(run.val, "val", run.val_root, run.num_val, run.image_size, run.seed,
                       hide_ground_truth=True)
    samples = [val[i] for i in range(min(3, len(val)))]
    columns = {}
    after = (("adapted", f"after ({ADAPTED})") if labels["adapted"] in predictors
             else ("best", "after (best.pt)"))
    for key, title in (("start", "before"), after):
        predict = predictors[labels[key]]
        batches = [collate_stereo([s]) for s in samples]
        columns[title] = [predict(b["left"], b["right"])[0, 0].numpy() for b in batches]
    save_comparison_strip([s["left"] for s in samples], columns, os.path.join(run.out, "comparison.png"))
    return 0


__all__ = ["train_and_report", "test_sets", "adaptation_report", "with_changes", "relative_change",
           "ground_truth_photometric", "row_labels", "best_iteration", "SOURCE_TOLERANCE"]
