"""The premise of Zoom and Learn, checked against ground truth: is the zoomed prediction a
better teacher than the plain one?

ZOLE trains S(P) towards the pseudo ground truth of eq. (1), D = (1/r) down_r(S(up_r(P))).
That helps only if D is closer to the truth than S, and if pushing S towards D does not simply
move every disparity one way (a zoomed DispNetC that under-estimates, trained towards itself,
shrinks all disparities iteration after iteration). On a dataset with ground truth this module
measures, for each zoom ratio r:

1. ``zoom_premise``: the fraction of valid pixels where |D - GT| < |S - GT| ("closer"); among
   the pixels where |D - S| > a tolerance ("pushed"), the fraction where sign(D - S) =
   sign(GT - S) ("towards"); mean(D - S); EPE and 3-px error of S and D;
2. the same call: per ground-truth bin (``bins`` equal bins from the smallest true disparity
   to its ``percentile``-th percentile, pooled over the pairs), mean prediction / mean truth
   for S and for each D (1 is unbiased; a ratio below 1 under-estimates); and each pair's
   level, |log(mean prediction / mean truth)| over its valid pixels, its median and mean over
   the pairs for S and for each D, and the fraction of the pairs whose level D has closer to
   the truth than S. Pixel counts can favour D while its per-pair level is as far off as S's:
   on the embedded phone domain (about 10% off per pair, against 1% on synthetic-80) that is
   what made the student worse (docs/RESULTS.md, "What in D does the harm");
3. ``drift_test``: the mean predicted disparity over the pairs before and after a few
   iterations of target-only self-training (the L1 to D of Algorithm 1, ``mode zole-s``: no
   ground truth, no synthetic pairs, no graph term), one fresh copy of the model per r and
   r = 1 as control. At r = 1, D is the training forward itself, so only weight decay moves
   the weights there.

Every function takes predictors (callables), so tests can give constructed answers;
``run_premise`` is ``tools/check_premise.py``.
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from zole.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
from zole.cli import write_resolved_config
from zole.config import ComputeOptions, ZoleConfig
from zole.data import InMemoryCache, RandomCrop, collate_stereo
from zole.data.factory import EMBEDDED, KINDS, evaluation_data
from zole.data.sample import DOMAIN_TARGET
from zole.data.wrapper import DatasetWrapper
from zole.devices import resolve_device
from zole.evaluation import model_predictor
from zole.metrics import THREE_PIXEL
from zole.report import write_json
from zole.training.engine import Distributed, TrainingDiverged, build_optimizer
from zole.training.stream import BatchStream
from zole.models import make_trainable
from zole.training.zole_train import ZoleRun, make_step

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover - tqdm is in requirements.txt
    tqdm = None

__all__ = ["DEFAULT_ZOOMS", "DEFAULT_DATASETS", "MapStats", "ZoomComparison", "PremiseResult",
           "DriftResult", "bin_edges", "binned_ratio", "zoom_premise", "prediction_summary",
           "self_train", "drift_test", "premise_markdown", "PremiseConfig", "run_premise"]

# The paper found r in 1.2 .. 2 to work and used 1.5.
DEFAULT_ZOOMS = (1.2, 1.5, 2.0)
# Both embedded domains: the phone target and the source it was trained on.
DEFAULT_DATASETS = ("phone", "synthetic-80")
# The adaptation's learning rate (Section 5.1), defined once in zole.config.
PAPER_LR = ZoleConfig().solver.lr

Predictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class MapStats:
    """One disparity map (S, or D at one r) against the truth, over the valid pixels."""

    epe: float
    three_px: float
    mean: float                  # mean prediction over the valid pixels
    bin_ratio: Tuple[float, ...]  # mean prediction / mean truth per ground-truth bin (NaN: empty)
    bin_epe: Tuple[float, ...] = ()       # EPE per ground-truth bin (NaN: empty)
    bin_three_px: Tuple[float, ...] = ()  # 3-px error per ground-truth bin (NaN: empty)
    three_px_far: float = math.nan  # 3-px error where the truth >= a tenth of the top bin edge
    # Each pair's level: |log(mean prediction / mean truth)| over its valid pixels, median and
    # mean over the pairs (inf where a pair's mean prediction is not positive).
    pair_level_median: float = math.nan
    pair_level_mean: float = math.nan


@dataclass
class ZoomComparison:
    """D at one zoom ratio r against S (r = 1)."""

    zoom: float
    d: MapStats
    closer: float      # fraction of valid pixels with |D - GT| < |S - GT|
    pushed: float      # fraction of valid pixels with |D - S| > tolerance
    towards: float     # among the pushed pixels: fraction with sign(D - S) = sign(GT - S)
    mean_shift: float  # mean(D - S) over the valid pixels
    level_closer: float = math.nan  # fraction of the pairs whose level D has closer to the truth than S

    @property
    def holds(self) -> bool:
        """D is the better teacher on most pixels and pushes S towards the truth on most."""
        return self.closer > 0.5 and self.towards > 0.5


@dataclass
class PremiseResult:
    pairs: int
    valid_pixels: int
    mean_truth: float
    tolerance: float
    bin_edges: Tuple[float, ...]
    bin_pixels: Tuple[int, ...]
    s: MapStats
    zooms: Tuple[ZoomComparison, ...]


@dataclass
class DriftResult:
    """Target-only self-training at one r: the mean prediction before and after."""

    zoom: float
    iterations: int
    teacher_every: int   # D's weights refreshed every this many iterations (1: the current ones)
    mean_before: float   # mean of S over every pixel of the evaluation pairs
    mean_after: float
    ratio: float         # mean_after / mean_before
    epe_before: float    # NaN without ground truth
    epe_after: float
    loss_first: float    # the L1 to D of the first and last iteration (NaN for 0 iterations)
    loss_last: float


# -- bins ------------------------------------------------------------------------------------
def bin_edges(truth: np.ndarray, bins: int = 8, percentile: float = 99.0) -> np.ndarray:
    """``bins + 1`` equal-width edges from the smallest finite value of ``truth`` to its
    ``percentile``-th percentile (the top tail is left out of every bin)."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    if not 0 < percentile <= 100:
        raise ValueError(f"the bin percentile must be in (0, 100], got {percentile}")
    values = np.asarray(truth, dtype=np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("no finite ground truth to place bins on")
    return np.linspace(values.min(), np.percentile(values, percentile), bins + 1)


def _bin_index(truth: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each value: [e_k, e_k+1) with the last bin closed; -1 outside the edges."""
    index = np.searchsorted(edges, truth, side="right") - 1
    index[truth == edges[-1]] = len(edges) - 2
    index[(truth < edges[0]) | (truth > edges[-1])] = -1
    return index


def _bin_sums(values: np.ndarray, index: np.ndarray, bins: int) -> np.ndarray:
    inside = index >= 0
    return np.bincount(index[inside], weights=values[inside].astype(np.float64), minlength=bins)


def binned_ratio(pred: np.ndarray, truth: np.ndarray,
                 edges: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(mean pred / mean truth, pixel count) per bin of the truth; NaN for an empty bin.
    Pixels with a non-finite truth are left out."""
    pred = np.asarray(pred, dtype=np.float64).ravel()
    truth = np.asarray(truth, dtype=np.float64).ravel()
    if pred.shape != truth.shape:
        raise ValueError(f"prediction ({pred.size} values) and truth ({truth.size}) differ in size")
    valid = np.isfinite(truth)
    pred, truth = pred[valid], truth[valid]
    bins = len(edges) - 1
    index = _bin_index(truth, edges)
    counts = np.bincount(index[index >= 0], minlength=bins)
    return _ratio(_bin_sums(pred, index, bins), _bin_sums(truth, index, bins)), counts


def _ratio(numerator, denominator):
    numerator, denominator = np.asarray(numerator, float), np.asarray(denominator, float)
    out = np.full(numerator.shape, math.nan)
    np.divide(numerator, denominator, out=out, where=denominator != 0)
    return out


# -- passes over a dataset -------------------------------------------------------------------
def _progress(iterable, enabled: bool, **options):
    return tqdm(iterable, **options) if enabled and tqdm is not None else iterable


def _batches(dataset, batch_size: int, progress: bool = False,
             description: str = "") -> Iterator[Tuple[List[int], dict]]:
    """(dataset indices, collated batch); pairs of different sizes go one at a time."""
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    starts = _progress(range(0, len(dataset), batch_size), progress, desc=description,
                       unit="batch", dynamic_ncols=True)
    for start in starts:
        indices = list(range(start, min(len(dataset), start + batch_size)))
        samples = [dataset[i] for i in indices]
        if len({s["left"].shape for s in samples}) > 1:
            for index, sample in zip(indices, samples):
                yield [index], collate_stereo([sample])
        else:
            yield indices, collate_stereo(samples)


def _truths(dataset, ground_truth) -> List[Optional[np.ndarray]]:
    """The ground truth of every pair as float32 arrays (None where a pair has none)."""
    out = []
    for index in range(len(dataset)):
        truth = ground_truth[index] if ground_truth is not None else dataset[index]["disp"]
        out.append(None if truth is None else np.asarray(truth, dtype=np.float32))
    return out


def _map(prediction: torch.Tensor, row: int, shape) -> np.ndarray:
    disparity = prediction[row, 0].detach().cpu().numpy().astype(np.float64)
    if disparity.shape != tuple(shape):
        raise ValueError(f"the predictor returned {disparity.shape}, expected {tuple(shape)}")
    return disparity


class _MapSums:
    """Running sums of one map's errors and per-bin predictions over the valid pixels."""

    def __init__(self, bins: int, far_from: float = math.inf):
        self.abs_error = self.wrong = self.total = 0.0
        self.per_bin = np.zeros(bins)
        self.error_per_bin = np.zeros(bins)
        self.wrong_per_bin = np.zeros(bins)
        self.far_from = far_from
        self.far_wrong = self.far_count = 0.0

    def add(self, pred: np.ndarray, truth: np.ndarray, index: np.ndarray) -> None:
        error = np.abs(pred - truth)
        wrong = ~(error <= THREE_PIXEL)  # non-finite counts as wrong
        bins = len(self.per_bin)
        self.abs_error += float(error.sum())
        self.wrong += float(wrong.sum())
        self.total += float(pred.sum())
        self.per_bin += _bin_sums(pred, index, bins)
        self.error_per_bin += _bin_sums(error, index, bins)
        self.wrong_per_bin += _bin_sums(wrong, index, bins)
        far = truth >= self.far_from
        self.far_wrong += float(wrong[far].sum())
        self.far_count += float(far.sum())

    def stats(self, count: int, truth_per_bin: np.ndarray, pixels_per_bin: np.ndarray) -> MapStats:
        return MapStats(epe=self.abs_error / count, three_px=self.wrong / count,
                        mean=self.total / count,
                        bin_ratio=tuple(float(v) for v in _ratio(self.per_bin, truth_per_bin)),
                        bin_epe=tuple(float(v) for v in _ratio(self.error_per_bin, pixels_per_bin)),
                        bin_three_px=tuple(float(v) for v in _ratio(self.wrong_per_bin,
                                                                     pixels_per_bin)),
                        three_px_far=float(_ratio(self.far_wrong, self.far_count)))


def _level_error(pred: np.ndarray, mean_truth: float) -> float:
    """|log(mean prediction / mean truth)| of one pair's valid pixels (inf: no positive mean)."""
    mean_pred = float(np.mean(pred))
    if not (mean_pred > 0 and mean_truth > 0):
        return math.inf
    return abs(math.log(mean_pred / mean_truth))


def _with_levels(stats: MapStats, errors: Sequence[float]) -> MapStats:
    errors = np.asarray(errors, dtype=np.float64)
    return replace(stats, pair_level_median=float(np.median(errors)),
                   pair_level_mean=float(np.mean(errors)))


def zoom_premise(predictor_at: Callable[[float], Predictor], dataset, ground_truth=None,
                 zooms: Sequence[float] = DEFAULT_ZOOMS, bins: int = 8,
                 percentile: float = 99.0, tolerance: float = 0.1, batch_size: int = 4,
                 progress: bool = False) -> PremiseResult:
    """Parts 1 and 2 of the check: D at each r against S and the ground truth.

    ``predictor_at(r)`` is the batch predictor (B x 3 x H x W BGR 0..255 -> B x 1 x H x W
    positive disparity) at zoom r; r = 1 gives S. For a network:
    ``lambda r: zole.evaluation.model_predictor(model, r)`` (eq. 1). ``ground_truth``:
    indexable of H x W maps (NaN invalid) aligned with ``dataset``; None: the samples' ``disp``.
    A pixel is valid where the truth is finite. ValueError when no pixel is.
    """
    zooms = [float(zoom) for zoom in zooms]
    if not zooms or any(not (math.isfinite(z) and z > 0) for z in zooms):
        raise ValueError(f"zoom ratios must be positive finite numbers, got {zooms}")
    if tolerance < 0:
        raise ValueError(f"the push tolerance must be >= 0, got {tolerance}")
    truths = _truths(dataset, ground_truth)
    finite = [t[np.isfinite(t)] for t in truths if t is not None]
    if not finite or sum(v.size for v in finite) == 0:
        raise ValueError("the premise check needs ground truth; no pixel of the dataset has any")
    edges = bin_edges(np.concatenate(finite), bins, percentile)

    predictors = {zoom: predictor_at(zoom) for zoom in [1.0] + zooms}
    far_from = float(edges[-1]) / 10  # "a tenth of the range": the top bin edge
    s_sums = _MapSums(bins, far_from)
    d_sums = {zoom: _MapSums(bins, far_from) for zoom in zooms}
    counts = {zoom: {"closer": 0, "pushed": 0, "towards": 0, "shift": 0.0} for zoom in zooms}
    truth_per_bin, pixels_per_bin, valid_pixels, truth_total = np.zeros(bins), np.zeros(bins, int), 0, 0.0
    levels = {zoom: [] for zoom in [1.0] + zooms}  # per pair: |log(mean prediction / mean truth)|
    for indices, batch in _batches(dataset, batch_size, progress, "premise"):
        predictions = {zoom: predict(batch["left"], batch["right"])
                       for zoom, predict in predictors.items()}
        for row, index in enumerate(indices):
            truth = truths[index]
            if truth is None:
                continue
            valid = np.isfinite(truth)
            if not valid.any():
                continue
            gt = truth[valid].astype(np.float64)
            bin_index = _bin_index(gt, edges)
            valid_pixels += gt.size
            truth_total += float(gt.sum())
            truth_per_bin += _bin_sums(gt, bin_index, bins)
            pixels_per_bin += np.bincount(bin_index[bin_index >= 0], minlength=bins)
            s = _map(predictions[1.0], row, truth.shape)[valid]
            s_sums.add(s, gt, bin_index)
            pair_truth = float(gt.mean())
            levels[1.0].append(_level_error(s, pair_truth))
            for zoom in zooms:
                d = _map(predictions[zoom], row, truth.shape)[valid]
                d_sums[zoom].add(d, gt, bin_index)
                levels[zoom].append(_level_error(d, pair_truth))
                pushed = np.abs(d - s) > tolerance
                count = counts[zoom]
                count["closer"] += int((np.abs(d - gt) < np.abs(s - gt)).sum())
                count["pushed"] += int(pushed.sum())
                count["towards"] += int((np.sign(d - s) == np.sign(gt - s))[pushed].sum())
                count["shift"] += float((d - s).sum())
    s_levels = np.asarray(levels[1.0])
    comparisons = tuple(
        ZoomComparison(zoom=zoom, d=_with_levels(d_sums[zoom].stats(valid_pixels, truth_per_bin, pixels_per_bin),
                                                 levels[zoom]),
                       level_closer=float(np.mean(np.asarray(levels[zoom]) < s_levels)),
                       closer=counts[zoom]["closer"] / valid_pixels,
                       pushed=counts[zoom]["pushed"] / valid_pixels,
                       towards=(counts[zoom]["towards"] / counts[zoom]["pushed"]
                                if counts[zoom]["pushed"] else math.nan),
                       mean_shift=counts[zoom]["shift"] / valid_pixels)
        for zoom in zooms)
    return PremiseResult(pairs=len(dataset), valid_pixels=valid_pixels,
                         mean_truth=truth_total / valid_pixels, tolerance=float(tolerance),
                         bin_edges=tuple(float(e) for e in edges),
                         bin_pixels=tuple(int(c) for c in pixels_per_bin),
                         s=_with_levels(s_sums.stats(valid_pixels, truth_per_bin, pixels_per_bin),
                                        levels[1.0]),
                         zooms=comparisons)


def prediction_summary(predict: Predictor, dataset, ground_truth=None, batch_size: int = 4,
                       progress: bool = False) -> Dict[str, float]:
    """``{"mean", "epe", "3px"}``: the mean prediction over every pixel of the pairs, and the
    errors pooled over the valid pixels (NaN without ground truth)."""
    truths = _truths(dataset, ground_truth)
    total = pixels = abs_error = wrong = valid_pixels = 0.0
    for indices, batch in _batches(dataset, batch_size, progress, "summary"):
        prediction = predict(batch["left"], batch["right"])
        for row, index in enumerate(indices):
            disparity = _map(prediction, row, batch["left"].shape[-2:])
            total += float(disparity.sum())
            pixels += disparity.size
            truth = truths[index]
            if truth is not None:
                valid = np.isfinite(truth)
                error = np.abs(disparity[valid] - truth[valid])
                abs_error += float(error.sum())
                wrong += float((~(error <= THREE_PIXEL)).sum())
                valid_pixels += error.size
    return {"mean": total / pixels if pixels else math.nan,
            "epe": abs_error / valid_pixels if valid_pixels else math.nan,
            "3px": wrong / valid_pixels if valid_pixels else math.nan}


# -- drift -----------------------------------------------------------------------------------
class _Unlabelled(DatasetWrapper):
    """The pairs as target-domain samples of Algorithm 1: no ground truth reaches training."""

    def __getitem__(self, index: int) -> dict:
        sample = dict(self.dataset[index])
        sample["disp"], sample["domain"] = None, DOMAIN_TARGET
        sample.pop("proxy", None)
        return sample


def _check_crop(crop: Tuple[int, int], dataset) -> Tuple[int, int]:
    crop = (int(crop[0]), int(crop[1]))
    if min(crop) < 1 or crop[0] % 64 or crop[1] % 64:
        raise ValueError(f"drift crop {crop[0]} x {crop[1]} (H x W): DispNetC trains on "
                         "multiples of 64")
    for index in range(len(dataset)):
        height, width = dataset[index]["left"].shape[:2]
        if crop[0] > height or crop[1] > width:
            raise ValueError(f"drift crop {crop[0]} x {crop[1]} (H x W) is larger than pair "
                             f"{index} ({height} x {width})")
    return crop


def self_train(model: torch.nn.Module, dataset, zoom: float, iterations: int = 30,
               batch_size: int = 2, crop: Tuple[int, int] = (256, 256), lr: float = PAPER_LR,
               seed: int = 0, progress: bool = False, teacher_every: int = 1) -> List[float]:
    """Train ``model`` in place for ``iterations`` steps of target-only self-training on random
    ``crop``s of ``dataset``'s pairs; returns the L1 to D of each step.

    The step is Algorithm 1's own (``zole.training.zole_train.make_step``, mode ``zole-s``:
    D from eq. (1) at ``zoom``, L1 of the full-resolution S to D), with every pair a target
    pair; D's weights are refreshed every ``teacher_every`` iterations (1: the current
    weights, Algorithm 1 as printed; ``ZoomTeacher``); Adam as ``build_optimizer`` makes it
    (the paper's solver, lr ``lr``, deconvolution biases frozen).
    """
    if iterations < 0:
        raise ValueError(f"drift iterations must be >= 0, got {iterations}")
    if not (math.isfinite(lr) and lr >= 0):
        raise ValueError(f"the drift learning rate must be >= 0, got {lr}")
    crop = _check_crop(crop, dataset)
    paper = ZoleConfig()
    cfg = replace(paper, mode="zole-s", zoom=float(zoom), batch_size=batch_size, crop=crop,
                  iterations=iterations, solver=replace(paper.solver, lr=lr),
                  teacher_every=teacher_every)
    run = ZoleRun(zole=cfg, seed=seed)
    device = next(model.parameters()).device
    stream = BatchStream(RandomCrop(_Unlabelled(dataset), crop, seed=seed), batch_size, seed)
    make_trainable(model)  # load_checkpoint gives an eval model without gradients
    optimizer = build_optimizer(model, cfg.solver)
    step = make_step(run, model, model, stream, Distributed(0, 1, device))
    losses = []
    for iteration in _progress(range(iterations), progress, desc=f"drift r = {zoom:g}",
                               unit="it", dynamic_ncols=True):
        out = step(iteration)
        loss = out["loss"]
        if not torch.isfinite(loss.detach()):
            raise TrainingDiverged(f"self-training at r = {zoom:g}: the L1 to D became "
                                   f"non-finite at iteration {iteration}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(out["l1"]))
    model.eval()
    return losses


def drift_test(model: torch.nn.Module, dataset, ground_truth=None,
               zooms: Sequence[float] = (1.0,) + DEFAULT_ZOOMS, iterations: int = 30,
               batch_size: int = 2, crop: Tuple[int, int] = (256, 256), lr: float = PAPER_LR,
               seed: int = 0, eval_batch_size: int = 4, progress: bool = False,
               teacher_every: Sequence[int] = (1,)) -> List[DriftResult]:
    """Part 3: for each D-weights refresh interval of ``teacher_every`` and each r, a copy of
    ``model`` self-trained by ``self_train`` on the pairs of ``dataset``, and the mean
    prediction (and EPE) over the same pairs before and after. ``model`` itself is not
    changed."""
    before = prediction_summary(model_predictor(model), dataset, ground_truth, eval_batch_size)
    results = []
    for every, zoom in [(every, zoom) for every in teacher_every for zoom in zooms]:
        trained = copy.deepcopy(model)
        losses = self_train(trained, dataset, zoom, iterations, batch_size, crop, lr, seed,
                            progress, teacher_every=every)
        after = prediction_summary(model_predictor(trained), dataset, ground_truth,
                                   eval_batch_size)
        results.append(DriftResult(
            zoom=float(zoom), iterations=iterations, teacher_every=int(every),
            mean_before=before["mean"],
            mean_after=after["mean"], ratio=float(_ratio(after["mean"], before["mean"])),
            epe_before=before["epe"], epe_after=after["epe"],
            loss_first=losses[0] if losses else math.nan,
            loss_last=losses[-1] if losses else math.nan))
    return results


# -- report ----------------------------------------------------------------------------------
def _number(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}"


def _percent(value) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.1f}%"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def _teacher_label(drift: DriftResult) -> str:
    if drift.teacher_every == 1:
        return "current (Algorithm 1 as printed)"
    if drift.teacher_every == 0:
        return "fixed (never refreshed)"
    if drift.teacher_every >= drift.iterations:
        return f"fixed (refreshed every {drift.teacher_every})"
    return f"refreshed every {drift.teacher_every}"


def premise_markdown(title: str, premise: PremiseResult, drift: Sequence[DriftResult]) -> str:
    """The three tables of one dataset."""
    rows = [["S (r = 1)", "-", "-", "-", "-", _number(premise.s.epe), _percent(premise.s.three_px),
             _number(premise.s.mean), "-"]]
    for c in premise.zooms:
        rows.append([f"D (r = {c.zoom:g})", _percent(c.closer), _percent(c.towards),
                     _percent(c.pushed), _number(c.mean_shift), _number(c.d.epe),
                     _percent(c.d.three_px), _number(c.d.mean), "yes" if c.holds else "no"])
    first = _table(["map", "D closer to GT", "push towards GT", f"pushed (abs(D - S) > {premise.tolerance:g} px)",
                    "mean(D - S)", "EPE", "3-px error", "mean prediction", "premise holds"], rows)
    edges = premise.bin_edges
    bins = [f"{edges[k]:.1f}-{edges[k + 1]:.1f}" for k in range(len(edges) - 1)]
    ratios = [["pixels"] + [str(n) for n in premise.bin_pixels],
              ["S (r = 1)"] + [_number(v, 2) for v in premise.s.bin_ratio]]
    ratios += [[f"D (r = {c.zoom:g})"] + [_number(v, 2) for v in c.d.bin_ratio]
               for c in premise.zooms]
    second = _table(["GT bin (px)"] + bins, ratios)
    accuracy = _table(["GT bin (px)"] + bins,
                      [["S: EPE"] + [_number(v, 2) for v in premise.s.bin_epe],
                       ["S: 3-px error"] + [_percent(v) for v in premise.s.bin_three_px]])
    levels = _table(["map", "median over the pairs", "mean", "pairs whose level D has closer to the truth than S"],
                    [["S (r = 1)", _number(premise.s.pair_level_median), _number(premise.s.pair_level_mean), "-"]]
                    + [[f"D (r = {c.zoom:g})", _number(c.d.pair_level_median), _number(c.d.pair_level_mean),
                        _percent(c.level_closer)] for c in premise.zooms])
    far = (f"3-px error of S where the truth is at least a tenth of the top bin edge "
           f"({edges[-1] / 10:.1f} px): {_percent(premise.s.three_px_far)}.")
    third = _table(["self-training r", "D's weights", "iterations", "mean S before", "mean S after",
                    "after / before", "EPE before", "EPE after", "L1 to D first", "L1 to D last"],
                   [[f"{d.zoom:g}" + (" (control)" if d.zoom == 1.0 and d.teacher_every == 1 else ""),
                     _teacher_label(d), str(d.iterations),
                     _number(d.mean_before), _number(d.mean_after), _number(d.ratio),
                     _number(d.epe_before), _number(d.epe_after), _number(d.loss_first),
                     _number(d.loss_last)] for d in drift])
    holding = [f"{c.zoom:g}" for c in premise.zooms if c.holds]
    verdict = (f"The premise (D closer to the truth than S on more than half of the pixels, and "
               f"the push from S to D towards the truth on more than half of the pixels it "
               f"moves) holds at r = {', '.join(holding)}." if holding else
               "The premise (D closer to the truth than S on more than half of the pixels, and "
               "the push from S to D towards the truth on more than half of the pixels it "
               "moves) holds at no r.")
    return (f"### {title}\n\n{premise.valid_pixels} valid pixels, mean true disparity "
            f"{premise.mean_truth:.3f} px. {verdict}\n\n"
            f"D against S and the ground truth (valid pixels):\n\n{first}\n\n"
            f"Mean prediction / mean truth per ground-truth bin:\n\n{second}\n\n"
            f"Each pair's level, abs(log(mean prediction / mean truth)) over its valid pixels "
            f"(0.1: about 10% off). Labels whose level is off per pair, even S's own level "
            f"put on the true disparity map, made a student worse on the embedded domains "
            f"(docs/RESULTS.md, 'What in D does the harm'):\n\n{levels}\n\n"
            f"The model (S) per ground-truth bin:\n\n{accuracy}\n\n{far}\n\n"
            f"Target-only self-training (L1 to D, no ground truth); mean S over every pixel "
            f"of the pairs:\n\n"
            f"{third}\n")


def _jsonable(value):
    """Dataclasses as dicts, NaN as None (standard JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    return value


@dataclass
class PremiseConfig(ComputeOptions):
    """Settings of ``tools/check_premise.py`` (flags are derived from these fields)."""

    checkpoint: Optional[str] = field(default=None, metadata={"help": f"model checkpoint (default: the shipped {DEFAULT_CHECKPOINT.name})"})
    dataset: Tuple[str, ...] = field(default=DEFAULT_DATASETS, metadata={"help": "datasets with ground truth, checked one after the other", "choices": KINDS})
    root: Optional[str] = field(default=None, metadata={"help": "root of the real dataset in --dataset"})
    split: str = field(default="test", metadata={"help": "train, val or test", "choices": ("train", "val", "test")})
    pairs: int = field(default=16, metadata={"help": "evaluation pairs per dataset (also the self-training pairs)"})
    image_size: Tuple[int, int] = field(default=(320, 320), metadata={"help": "H W of the embedded data"})
    seed: int = field(default=0, metadata={"help": "seed of the embedded data and of the crops"})
    zooms: Tuple[float, ...] = field(default=DEFAULT_ZOOMS, metadata={"help": "zoom ratios r of eq. (1)"})
    bins: int = field(default=8, metadata={"help": "ground-truth bins of the ratio table"})
    bin_percentile: float = field(default=99.0, metadata={"help": "the bins end at this percentile of the ground truth"})
    tolerance: float = field(default=0.1, metadata={"help": "px: pixels with |D - S| above it are 'pushed'"})
    batch_size: int = field(default=4, metadata={"help": "pairs per forward pass of the evaluation"})
    drift_iterations: int = field(default=30, metadata={"help": "self-training iterations per r"})
    drift_batch_size: int = field(default=2, metadata={"help": "crops per self-training iteration"})
    drift_crop: Tuple[int, int] = field(default=(256, 256), metadata={"help": "H W of the self-training crops (multiples of 64)"})
    drift_teacher_every: Tuple[int, ...] = field(default=(1, ZoleConfig().teacher_every), metadata={"help": "self-training runs per r, one per interval between refreshes of D's weights (1: the current weights, Algorithm 1 as printed; 0: never refreshed; tools/train_zole.py's --teacher-every)"})
    drift_lr: float = field(default=PAPER_LR, metadata={"help": "self-training learning rate (the paper's)"})
    output: str = field(default="runs/premise", metadata={"help": "output folder"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})


def _check_config(config: PremiseConfig) -> None:
    if not config.dataset:
        raise ValueError("--dataset needs at least one dataset")
    if "kitti-object" in config.dataset:
        raise ValueError("kitti-object has no ground truth; the premise check needs it")
    real = [kind for kind in config.dataset if kind not in EMBEDDED]
    if len(real) > 1:
        raise ValueError(f"one --root serves one real dataset, got {', '.join(real)}")
    if real and config.root is None:
        raise ValueError(f"dataset {real[0]!r} needs --root")
    if config.pairs < 1:
        raise ValueError(f"--pairs must be >= 1, got {config.pairs}")
    if not config.zooms or any(not (math.isfinite(z) and z > 0) for z in config.zooms):
        raise ValueError(f"--zooms must be positive finite numbers, got {list(config.zooms)}")
    if config.batch_size < 1 or config.drift_batch_size < 1:
        raise ValueError("--batch-size and --drift-batch-size must be >= 1")
    if config.drift_iterations < 0:
        raise ValueError(f"--drift-iterations must be >= 0, got {config.drift_iterations}")
    if not config.drift_teacher_every or min(config.drift_teacher_every) < 0:
        raise ValueError(f"--drift-teacher-every: give intervals >= 0 (0: never refreshed), got "
                         f"{' '.join(map(str, config.drift_teacher_every)) or 'none'}")
    if not (math.isfinite(config.drift_lr) and config.drift_lr >= 0):
        raise ValueError(f"--drift-lr must be >= 0, got {config.drift_lr}")
    if config.tolerance < 0:
        raise ValueError(f"--tolerance must be >= 0, got {config.tolerance}")
    bin_edges(np.zeros(1), config.bins, config.bin_percentile)  # checks bins and percentile
    if any(size % 64 or size < 64 for size in config.drift_crop):
        raise ValueError(f"--drift-crop {config.drift_crop[0]} {config.drift_crop[1]}: DispNetC "
                         "trains on multiples of 64")


def run_premise(config: PremiseConfig, argv: Optional[List[str]] = None) -> Dict[str, dict]:
    """Check every dataset of ``config``, print the tables and write ``premise.md``,
    ``premise.json`` and the resolved config into ``config.output``. Returns
    ``{dataset: {"premise": PremiseResult, "drift": [DriftResult]}}``."""
    _check_config(config)
    if config.threads:
        torch.set_num_threads(config.threads)
    model = load_checkpoint(config.checkpoint, map_location=resolve_device(config.device))
    os.makedirs(config.output, exist_ok=True)
    write_resolved_config(config.output, config, argv)
    drift_zooms = (1.0,) + tuple(float(z) for z in config.zooms if z != 1.0)
    name = config.checkpoint or f"shipped {DEFAULT_CHECKPOINT.name}"
    results, sections, report = {}, [], []
    for kind in config.dataset:
        dataset, ground_truth = evaluation_data(kind, config.split,
                                                None if kind in EMBEDDED else config.root,
                                                config.pairs, config.image_size, config.seed)
        dataset = InMemoryCache(dataset)
        truths = _truths(dataset, ground_truth)  # read once (the phone truth is rendered)
        premise = zoom_premise(lambda zoom: model_predictor(model, zoom), dataset, truths,
                               config.zooms, config.bins, config.bin_percentile,
                               config.tolerance, config.batch_size, config.progress)
        drift = drift_test(model, dataset, truths, drift_zooms, config.drift_iterations,
                           config.drift_batch_size, config.drift_crop, config.drift_lr,
                           config.seed, config.batch_size, config.progress,
                           config.drift_teacher_every)
        results[kind] = {"premise": premise, "drift": drift}
        title = f"Premise check: {name} on {kind} {config.split}, {len(dataset)} pairs"
        sections.append(premise_markdown(title, premise, drift))
        print(f"\n{sections[-1]}")
        plain = asdict(premise)
        for entry, comparison in zip(plain["zooms"], premise.zooms):
            entry["holds"] = comparison.holds
        report.append({"dataset": kind, "split": config.split, "pairs": len(dataset),
                       "premise": plain, "drift": [asdict(d) for d in drift]})
    with open(os.path.join(config.output, "premise.md"), "w") as handle:
        handle.write("\n".join(sections))
    write_json(os.path.join(config.output, "premise.json"),
               _jsonable({"checkpoint": config.checkpoint, "datasets": report}))
    return results
