"""Algorithm 1 of Zoom and Learn (Pang et al., CVPR 2018): fine-tuning on unlabelled pairs.

Each iteration draws a batch from the mixed list of target-domain pairs (no ground truth) and
synthetic pairs (ground truth), by default --target-fraction 1900 / 9900 = 0.19 of them target
as in the paper's phone experiment, whatever the pool sizes (``zole.data.mixed.MixedStereo``;
``--batch-mix list`` is the literal shuffled list of all pairs). For the target pairs of the
batch:

- the zoomed pseudo ground truth, eq. (1): D = (1/r) down_r(S(up_r(P); Theta(k))), computed
  without gradient (``zole.inference.predict_tensor(..., zoom=r)``) by the weights Theta(k) of
  ``ZoomTeacher``: by default (--teacher-every 0) a copy of the start model kept for the whole
  run; --teacher-every N refreshes the copy every N iterations (eq. (3)'s iteration k solved
  by N steps), --teacher-every 1 uses the current weights, Algorithm 1 as printed, which
  collapses on the phone domain (the README says how both were measured);
- with --pseudo-check T > 0 (off by default), D only where it passes a T-pixel left-right
  check against the right view's D (``left_right_checked``); the L1 ignores the other pixels;
- the current estimate S(P; Theta(k)) is the training forward itself, detached;
- the graph Laplacians come from (left image, current estimate, D) (``GraphLaplacianLayer``).

Loss = WeightedL1Loss(S, target; 1.2 on synthetic pairs, 1.0 on target pairs, target = the
ground truth or D) + 1.5 x GraphLaplacianLayer(S on the target pairs). The layer gives the
mean of s^T L s over the patches while the L1 is a mean over pixels, so read literally
(``--graph-normalization patch``) the graph term weighs m = patch_size^2 = 400 times more
against the data term than in the paper's eq. (4), where both are sums over the same pixels;
``--graph-normalization pixel``, the default (chosen by measurement, see the README), divides
it by m and keeps eq. (4)'s balance.

S is the full-resolution output: predict_flow1 (half the input size) clamped by NegReLU, resized bilinearly to the
crop size and negated (``losses.full_resolution``); no multi-scale term remains (unless
``--synthetic-loss multiscale`` adds pretraining's coarse terms on the synthetic pairs). Validation
every 500 iterations by the PSNR of the left image synthesised from the right image and the
predicted disparity, keeping the best model; the validation pairs are fed to the network at
--test-scale (4/3) times their size, as the paper feeds its 768 x 768 pairs at 1024 x 1024.

Modes on one code path: ``zole`` (the paper), ``zole-s`` (no graph term; it learns its own
finer output from D), ``dispnetc-80`` (fine-tuning on the synthetic pairs only), and the
baseline ``tonioni``: the target of a target pair is not D but the AD-Census disparity where
its left-right check passes (``zole.training.proxy``), no graph term.
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from layers import graph_laplacian_loss, weighted_l1_loss
from zole.baselines.ad_census import left_right_consistency
from zole.baselines.predictor import baseline_predictor
from zole.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
from zole.cli import UserError, add_preset_arguments, dataclass_from_arguments, with_leaves
from zole.config import (BATCH_MIXES, DISPNET_LOSS_WEIGHTS, GRAPH_NORMALIZATIONS, LR_POLICIES,
                         PSEUDO_LEVELS, SYNTHETIC_LOSSES, ZOLE_MODES, ZoleConfig)
from zole.data import InMemoryCache, MixedStereo, RandomCrop, Rescale, SyntheticAugment
from zole.data.mixed import fraction_block
from zole.data.factory import KINDS, make_dataset
from zole.inference import predict_tensor
from zole.metrics import psnr, warp_right_to_left
from zole.models import make_trainable
from zole.pt_format import model_with_weights, read_checkpoint, save_checkpoint
from zole.evaluation import evaluate, model_predictor

from .engine import RESUMABLE, all_finite, build_optimizer, cosine_learning_rate, finite_predictions
from .launch import RunOptions, RunParts, launch
from .losses import full_resolution, multiscale_l1_loss
from .presets import DEFAULT_PRESET, ZOLE_PRESETS
from .proxy import ProxyDisparity
from .stream import BatchStream


@dataclass
class ZoleRun(RunOptions):
    """A run of Algorithm 1: the paper's hyper-parameters plus data and bookkeeping."""

    zole: ZoleConfig = field(default_factory=ZoleConfig)
    checkpoint: Optional[str] = field(default=None, metadata={"help": f"pretrained model (default: the shipped {DEFAULT_CHECKPOINT.name})"})
    target: str = field(default="phone", metadata={"help": "target-domain training pairs (ground truth never used)", "choices": KINDS})
    target_root: Optional[str] = field(default=None, metadata={"help": "root of --target (real datasets)"})
    synthetic: str = field(default="synthetic-80", metadata={"help": "synthetic pairs with ground truth", "choices": KINDS})
    synthetic_root: Optional[str] = field(default=None, metadata={"help": "root of --synthetic"})
    val: str = field(default="phone", metadata={"help": "target-domain validation pairs (photometric, no ground truth)", "choices": KINDS})
    val_root: Optional[str] = field(default=None, metadata={"help": "root of --val"})
    num_target: Optional[int] = field(default=None, metadata={"help": "target training pairs (embedded: how many)"})
    num_synthetic: Optional[int] = field(default=None, metadata={"help": "synthetic training pairs"})
    num_val: Optional[int] = field(default=None, metadata={"help": "validation pairs"})
    num_test: Optional[int] = field(default=None, metadata={"help": "test pairs of each split in the report after training (None: as many as --num-val)"})
    image_size: Tuple[int, int] = field(default=(768, 768), metadata={"help": "H W of the embedded data (the paper's phone images: 768 x 768)"})
    proxy_max_disparity: int = field(default=64, metadata={"help": "--mode tonioni: AD-Census search range in pixels; --pseudo-level sgbm, sgbm-scale: StereoSGBM's"})
    batch_seed: Optional[int] = field(default=None, metadata={"help": "seed of the draws only: the crops, the augmentation, the batch mix and order (default: --seed); the pairs stay those of --seed, so runs that differ in it differ in their draws alone"})
    out: str = field(default="runs/zole", metadata={"help": "output folder"})
    preset: str = field(default="paper", metadata={"help": "cpu: sized for a 2-core machine; demo: cpu with make demo's two changes to Algorithm 1, half its learning rate and 600 iterations (the flags below show its values); paper: the published values. Other flags override the preset's values", "choices": tuple(ZOLE_PRESETS)})


def num_test_pairs(run: ZoleRun) -> Optional[int]:
    """How many pairs of each test split the report evaluates: ``--num-test``, else as many as
    ``--num-val`` (None: the whole split)."""
    return run.num_val if run.num_test is None else run.num_test


def cpu_preset(run: ZoleRun) -> ZoleRun:
    """``run`` with the cpu preset's values (``zole.training.presets.ZOLE_PRESETS``)."""
    return with_leaves(run, ZOLE_PRESETS["cpu"])


# What a run writes into OUT besides the trainer's own files, removed too by --overwrite: the
# model a finished run hands on (export it, adapt from it: best.pt blended with the start,
# ``write_adapted``), then the report's files (zole_report.train_and_report).
ADAPTED = "adapted.pt"
REPORT_FILES = (ADAPTED, "results.md", "results.json", "validation_psnr.png", "comparison.png")
# What --resume may change: the trainer's schedule and where it runs (engine.RESUMABLE), and
# --blend, which only mixes the finished run's best.pt with the start into adapted.pt.
ZOLE_RESUMABLE = RESUMABLE + ("blend",)


def presets() -> Dict[str, ZoleRun]:
    return {name: with_leaves(ZoleRun(), values) for name, values in ZOLE_PRESETS.items()}


def add_arguments(parser) -> None:
    """The flags of ZoleRun; --help shows the default preset's values and the other's."""
    add_preset_arguments(parser, ZoleRun, presets(), DEFAULT_PRESET)


def resolve_run(args) -> ZoleRun:
    """The preset's values (--preset, default cpu), then every flag given on the command line."""
    base = presets()[getattr(args, "preset", None) or DEFAULT_PRESET]
    return dataclass_from_arguments(ZoleRun, args, base)


def _check(run: ZoleRun) -> None:
    cfg = run.zole
    for flag, value, choices in (("--mode", cfg.mode, ZOLE_MODES),
                                 ("--graph-normalization", cfg.graph_normalization, GRAPH_NORMALIZATIONS),
                                 ("--pseudo-level", cfg.pseudo_level, PSEUDO_LEVELS),
                                 ("--synthetic-loss", cfg.synthetic_loss, SYNTHETIC_LOSSES),
                                 ("--lr-policy", cfg.lr_policy, LR_POLICIES),
                                 ("--batch-mix", cfg.batch_mix, BATCH_MIXES)):
        if value not in choices:
            raise UserError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")
    for flag, value, least in (("--iterations", cfg.iterations, 1), ("--batch-size", cfg.batch_size, 1),
                               ("--teacher-every", cfg.teacher_every, 0),
                               ("--val-every", cfg.val_every, 0), ("--threads", run.threads, 0),
                               ("--workers", run.workers, 0), ("--seed", run.seed, 0),
                               ("--batch-seed", 0 if run.batch_seed is None else run.batch_seed, 0)):
        if value < least:
            raise UserError(f"{flag} must be >= {least}, got {value}")
    for flag, value in (("--num-target", run.num_target), ("--num-synthetic", run.num_synthetic),
                        ("--num-val", run.num_val), ("--num-test", run.num_test)):
        if value is not None and value < 1:
            raise UserError(f"{flag} must be >= 1, got {value}")
    if not (math.isfinite(cfg.zoom) and cfg.zoom > 0):
        raise UserError(f"--zoom must be > 0, got {cfg.zoom}")
    if not (math.isfinite(cfg.solver.lr) and cfg.solver.lr > 0):
        raise UserError(f"--lr must be > 0, got {cfg.solver.lr}")
    if cfg.batch_mix == "fraction":
        try:
            fraction_block(cfg.target_fraction)  # raises unless 0 < F < 1
        except ValueError as error:  # it names its argument; the user knows the flag
            raise UserError(f"--{str(error).replace('target_fraction', 'target-fraction', 1)}") from None
    for flag, value in (("--test-scale", cfg.test_scale), ("--target-scale", cfg.target_scale),
                        ("--synthetic-scale", cfg.synthetic_scale)):
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"{flag} must be > 0, got {value}")
    if not (math.isfinite(cfg.blend) and 0 < cfg.blend <= 1):
        raise UserError(f"--blend must be in (0, 1] (1: best.pt's weights), got {cfg.blend}")
    if not (math.isfinite(cfg.weight_average) and 0 <= cfg.weight_average < 1):
        raise UserError(f"--weight-average must be in [0, 1) (0: off), got {cfg.weight_average}")
    if not (math.isfinite(cfg.sgbm_disagreement) and cfg.sgbm_disagreement >= 0):
        raise UserError(f"--sgbm-disagreement must be >= 0 (0: off), got {cfg.sgbm_disagreement}")
    if cfg.sgbm_disagreement > 0 and cfg.pseudo_level not in SGBM_LEVELS:
        raise UserError(f"--sgbm-disagreement needs --pseudo-level {' or '.join(SGBM_LEVELS)} "
                        f"(got {cfg.pseudo_level})")
    if not (math.isfinite(cfg.target_texture) and cfg.target_texture >= 0):
        raise UserError(f"--target-texture must be >= 0 (0: off), got {cfg.target_texture}")
    if cfg.target_texture > 0 and cfg.mode not in ("zole", "zole-s"):
        raise UserError(f"--target-texture weights the L1 to D: it needs --mode zole or zole-s "
                        f"(got {cfg.mode})")
    if not (math.isfinite(cfg.pseudo_check) and cfg.pseudo_check >= 0):
        raise UserError(f"--pseudo-check must be >= 0 (0: off), got {cfg.pseudo_check}")
    for size in cfg.crop:
        if size < 64 or size % 64:
            raise UserError(f"--crop {cfg.crop[0]} {cfg.crop[1]}: DispNetC needs positive multiples of 64")
    if any(c > s for c, s in zip(cfg.crop, run.image_size)) and run.target in ("phone",):
        raise UserError(f"--crop {cfg.crop[0]} {cfg.crop[1]} is larger than --image-size "
                        f"{run.image_size[0]} {run.image_size[1]}")
    for kind, flag, factor, embedded in (("target", "--target-scale", cfg.target_scale, ("phone",)),
                                         ("synthetic", "--synthetic-scale", cfg.synthetic_scale,
                                          ("synthetic", "synthetic-80"))):
        scaled = [round(s * factor) for s in run.image_size]
        if any(c > s for c, s in zip(cfg.crop, scaled)) and getattr(run, kind) in embedded:
            raise UserError(f"--crop {cfg.crop[0]} {cfg.crop[1]} is larger than the {kind} pairs "
                            f"at {flag} {factor:g} ({scaled[0]} x {scaled[1]})")


def _warn(run: ZoleRun) -> None:
    if run.zole.zoom < 1:
        print(f"warning: --zoom {run.zole.zoom} < 1 shrinks the pairs for the pseudo ground truth "
              f"(eq. 1), the opposite of the paper's zoom-in (1.5)", file=sys.stderr)


def _draw_seed(run: ZoleRun) -> int:
    """The seed of the training draws (crops, augmentation, batch mix and order)."""
    return run.seed if run.batch_seed is None else run.batch_seed


def _datasets(run: ZoleRun):
    """The training list of Algorithm 1 and the validation pairs."""
    cfg = run.zole
    draws = _draw_seed(run)
    synthetic = make_dataset(run.synthetic, "train", run.synthetic_root, run.num_synthetic,
                             run.image_size, run.seed, domain="synthetic")
    if cfg.synthetic_scale != 1.0:
        synthetic = Rescale(synthetic, cfg.synthetic_scale)
    synthetic = RandomCrop(SyntheticAugment(InMemoryCache(synthetic), seed=draws), cfg.crop, seed=draws)
    if cfg.mode == "dispnetc-80":
        train, shuffle = synthetic, True
    else:
        target = make_dataset(run.target, "train", run.target_root, run.num_target, run.image_size,
                              run.seed, domain="target", hide_ground_truth=True)
        if cfg.target_scale != 1.0:
            target = Rescale(target, cfg.target_scale)
        if cfg.mode == "tonioni":
            target = ProxyDisparity(target, run.proxy_max_disparity)
        target = RandomCrop(InMemoryCache(target), cfg.crop, seed=draws + 1)
        fraction = cfg.target_fraction if cfg.batch_mix == "fraction" else None
        train, shuffle = MixedStereo(target, synthetic, seed=draws, target_fraction=fraction), False
    val = make_dataset(run.val, "val", run.val_root, run.num_val, run.image_size, run.seed,
                       hide_ground_truth=True)
    return train, shuffle, InMemoryCache(val)


def _share(dist_info, local: float) -> float:
    """local / global count x world: turns a per-process mean into this process's part of
    the global mean, so DDP's gradient averaging equals one process on the whole batch."""
    total = dist_info.all_sum(local)
    return 0.0 if total == 0 else local * dist_info.world_size / total


class ZoomTeacher:
    """The weights that compute the zoomed pseudo ground truth D (eq. 1) at each iteration.

    ``every`` 1: the current weights, Algorithm 1 as printed. ``every`` N > 1: a copy of the
    weights taken at iterations 0, N, 2N, ... and kept for the N iterations that follow, so
    that each block of N steps solves eq. (3)'s problem for one Theta(k). ``every`` 0: one
    copy, taken at the first iteration and kept for the whole run (Theta(0), the start model,
    unless the run resumes one). With D from the
    current weights, the network chases its own shrinking output: ``tools/check_premise.py``'s
    drift test measures that collapse and its absence with a fixed copy. The copy is part of
    last.pt's training state (``state_dict``), so a resume is exact.
    """

    def __init__(self, model: torch.nn.Module, every: int):
        if every < 0:
            raise ValueError(f"teacher_every must be >= 0 (0: never refreshed), got {every}")
        self.model, self.every = model, int(every)
        self.copy: Optional[torch.nn.Module] = None
        self.taken_at: Optional[int] = None

    def _take(self, iteration: int) -> None:
        # Built from cloned tensors, not deep-copied: under DistributedDataParallel the
        # model's parameters carry the reducer's hooks, which must not be copied.
        weights = {name: value.detach().clone() for name, value in self.model.state_dict().items()}
        config = {"arch": self.model.arch, "width": self.model.width}
        self.copy = model_with_weights(config, weights, "the zoom teacher").eval().requires_grad_(False)
        self.taken_at = iteration

    def at(self, iteration: int) -> torch.nn.Module:
        """The network that computes D at ``iteration``."""
        if self.every == 1:
            return self.model
        # A new copy in each block of N iterations: the step calls this at every iteration
        # (``make_step``), so the copy is taken at 0, N, 2N, ...; a block whose first
        # iteration was skipped (a resume inside it) takes its copy at its first call.
        if self.copy is None or (self.every and iteration // self.every != self.taken_at // self.every):
            self._take(iteration)
        return self.copy

    def state_dict(self) -> dict:
        if self.copy is None:
            return {}
        return {"taken_at": self.taken_at, "weights": self.copy.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if not state:
            self.copy, self.taken_at = None, None
            return
        self._take(int(state["taken_at"]))
        self.copy.load_state_dict(state["weights"])


# The factors --pseudo-level photometric tries: 0.7 .. 1.4, 29 steps of 2.5%. The pretrained
# models' per-pair level on the embedded phone pairs is off by 9-17% (median), 16-19% (mean).
PHOTOMETRIC_SCALES = tuple(float(v) for v in torch.logspace(math.log10(0.7), math.log10(1.4), 29, dtype=torch.float64))


def photometric_level(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor,
                      scales=PHOTOMETRIC_SCALES) -> torch.Tensor:
    """Per pair, the factor of ``scales`` whose multiple of ``disparity`` (B x 1 x H x W, left
    view, positive) synthesises the left view from the right one with the highest PSNR (the
    paper's validation criterion, over the pixels whose source lies inside the right image);
    B x 1 x 1 x 1. The images alone decide: no ground truth."""
    # One warp per factor: batching the factors into one warp was 4x slower (float64 PSNR over
    # 29 copies of the pair).
    best = []
    for pair in range(disparity.shape[0]):
        l, r, d = left[pair:pair + 1], right[pair:pair + 1], disparity[pair:pair + 1]
        scores = []
        for scale in scales:
            synthesised, inside = warp_right_to_left(r, d * scale, return_mask=True)
            scores.append(psnr(synthesised, l, inside))
        best.append(scales[max(range(len(scales)), key=scores.__getitem__)])
    return torch.tensor(best, dtype=disparity.dtype, device=disparity.device).view(-1, 1, 1, 1)


# --pseudo-level sgbm fits D to StereoSGBM only where SGBM gives at least this share of a
# crop's pixels (LR-checked, speckle-filtered); where it gives less, SGBM says nothing and D
# is kept as eq. (1) gives it.
SGBM_MIN_COVERAGE = 0.05
# Where SGBM says something, the line a D + b must be a correction of D's level and spread:
# a slope within SGBM_SLOPES (2x either way) and at least SGBM_MIN_AGREEMENT of SGBM's pixels
# within SGBM_AGREEMENT_PIXELS (the benchmark's 3 px) of it. A pair whose line is not one
# gets no label at all: SGBM contradicts D there, and the truth of make demo's training
# crops (looked at afterwards, never in training) says both are then often wrong (D 30% of
# its pixels on average, against 7% elsewhere) and that such a line can move D's mean 5x
# from the truth (one batch of these wrecked the run with batch seed 2; docs/RESULTS.md,
# "Seeds, ZOLE-S and the SGBM line's guard"). The bounds were set before they were measured.
SGBM_SLOPES = (0.5, 2.0)
SGBM_MIN_AGREEMENT = 0.5
SGBM_AGREEMENT_PIXELS = 3.0
# The pseudo levels that map D onto StereoSGBM (sgbm_calibrated): the line, the scale alone.
SGBM_LEVELS = ("sgbm", "sgbm-scale")


def l1_line(x: np.ndarray, y: np.ndarray, iterations: int = 20,
            through_origin: bool = False) -> Tuple[float, float]:
    """(a, b) that minimise sum |a x + b - y| (1-D arrays), by iteratively reweighted least
    squares (weights 1 / max(|residual|, 0.05)). Where x spreads by less than 0.5 (its standard
    deviation: a fronto-parallel surface, no slope to fit) the line goes through the origin,
    a = median(y / x) over x > 0, b = 0; (1, 0) where there is nothing to fit.
    ``through_origin``: b = 0 always, a alone minimises sum |a x - y| (the same reweighting)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size == 0:
        return 1.0, 0.0
    if x.std() < 0.5:
        positive = x > 0
        return (float(np.median(y[positive] / x[positive])) if positive.any() else 1.0), 0.0
    a, b = 1.0, 0.0
    for _ in range(iterations):
        w = 1.0 / np.maximum(np.abs(a * x + b - y), 0.05)
        sxx, sxy = (w * x * x).sum(), (w * x * y).sum()
        if through_origin:
            if not sxx > 0:
                break
            a = sxy / sxx
            continue
        sw, sx, sy = w.sum(), (w * x).sum(), (w * y).sum()
        det = sw * sxx - sx * sx
        if not det > 0:
            break
        a, b = (sw * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det
    return float(a), float(b)


def sgbm_disparity(left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> torch.Tensor:
    """StereoSGBM's left-view disparity of each pair, B x 1 x H x W on the CPU, NaN where it
    has none (``baseline_predictor("sgbm")``: left-right check, uniqueness, speckle filter)."""
    return baseline_predictor("sgbm", max_disparity=max_disparity, fill="nan")(left, right)


def sgbm_calibrated(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor,
                    max_disparity: int, through_origin: bool = False,
                    matched: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``disparity`` (D, B x 1 x H x W, the left view's, positive) mapped per pair by the line
    a D + b that fits StereoSGBM's disparity of the same pair best in L1 (``l1_line``) on the
    pixels where SGBM has one (``baseline_predictor("sgbm")`` with ``max_disparity``, invalid
    pixels NaN: its left-right check, uniqueness and speckle filter). A pair keeps D where
    SGBM covers less than ``SGBM_MIN_COVERAGE`` of the pixels; it is all NaN (no label) where
    the slope a lies outside ``SGBM_SLOPES`` or fewer than ``SGBM_MIN_AGREEMENT`` of SGBM's
    pixels lie within ``SGBM_AGREEMENT_PIXELS`` of the line. The classical matcher has no
    learnt prior, so it gives each pair's disparity level and spread; D gives the dense
    structure. No ground truth.

    ``through_origin`` (``--pseudo-level sgbm-scale``): the line is a D, a scale alone, which
    leaves a zero disparity at zero. StereoSGBM's errors are one-sided on small disparities (it
    fattens the nearer surface over the background beside it, and reads no disparity below
    0): on make demo's phone training crops its mean error is +0.8 px below 4 px of truth
    (median +0.05), and the fitted intercept lifted D's small disparities by +0.45 px on
    average where eq. (1) gave -0.16 (docs/RESULTS.md, "The small disparities' over-estimate").

    ``matched``: the pairs' ``sgbm_disparity``, when the caller has it already."""
    if matched is None:
        matched = sgbm_disparity(left, right, max_disparity)
    mapped = []
    for d, sgbm in zip(disparity, matched[:, 0].numpy()):
        has = np.isfinite(sgbm) & (sgbm > 0)
        if has.mean() < SGBM_MIN_COVERAGE:
            mapped.append(d)
            continue
        x, y = d[0].detach().cpu().numpy()[has], sgbm[has]
        a, b = l1_line(x, y, through_origin=through_origin)
        agreement = float((np.abs(a * x + b - y) <= SGBM_AGREEMENT_PIXELS).mean())
        if SGBM_SLOPES[0] <= a <= SGBM_SLOPES[1] and agreement >= SGBM_MIN_AGREEMENT:
            mapped.append(d * a + b)
        else:  # SGBM contradicts D: no label
            mapped.append(torch.full_like(d, float("nan")))
    return torch.stack(mapped)


def pseudo_ground_truth(model, left: torch.Tensor, right: torch.Tensor, zoom: float,
                        level: str = "zoomed", max_disparity: int = 64,
                        sgbm: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The zoomed pseudo ground truth D of eq. (1), B x 1 x H x W, without gradient.

    ``level`` "zoomed": eq. (1) as printed. "unzoomed": each pair's D multiplied by
    mean(S(P)) / mean(D), S(P) the same weights' prediction at r = 1, so that D keeps the
    zoom's finer structure but not a shift of its level. The reason to try it: on the embedded
    phone domain the 18.2k-iteration model predicted less disparity the more the pair was
    enlarged (mean prediction / truth 0.88 at r = 1, 0.84 at 4/3). Measured (docs/RESULTS.md,
    "What moves the phone figures"): it slows the fall of the phone level over a run but does
    not stop it, because D was not what lowered it (D / S 0.98-1.03 during training).

    "photometric": each pair's D multiplied by ``photometric_level``, the factor whose warp
    fits the pair best. The reason to try it (docs/RESULTS.md, "What in D does the harm"):
    labels whose per-pair level is off made the student worse, even with the true disparity
    map under them, and on the phone pairs the warp's PSNR halves D's per-pair level error
    (median 0.095 -> 0.050 on 48 training pairs). Measured: it slows the decline in all three
    batch seeds but does not stop it.

    "sgbm": D mapped per pair by ``sgbm_calibrated`` to StereoSGBM's disparity (search range
    ``max_disparity``): the level and the spread from a matcher with no learnt prior, the
    structure from the zoom. The reason to try it: on 32 phone training pairs the per-pair
    level error (median) of D at r = 1.5 falls from 0.051 to 0.012 and its 3-px error from
    4.0% to 2.7%, where the photometric level only halves the former (docs/RESULTS.md,
    "D's level from StereoSGBM"). A pair whose line is no level correction comes back all NaN
    (``sgbm_calibrated``): no label. "sgbm-scale": the same with the line through the origin.
    ``sgbm``: the pairs' ``sgbm_disparity``, when the caller has it already.
    """
    if level not in PSEUDO_LEVELS:
        raise ValueError(f"level must be one of {', '.join(PSEUDO_LEVELS)}, got {level!r}")
    fine = predict_tensor(model, left, right, zoom=zoom)
    if level == "photometric":
        return fine * photometric_level(left, right, fine)
    if level in SGBM_LEVELS:
        return sgbm_calibrated(left, right, fine, max_disparity,
                               through_origin=level == "sgbm-scale", matched=sgbm)
    if level == "zoomed" or zoom == 1:
        return fine
    plain = predict_tensor(model, left, right).mean(dim=(1, 2, 3), keepdim=True)
    mean = fine.mean(dim=(1, 2, 3), keepdim=True)
    # a D with no disparity left to rescale (mean ~ 0) is kept as it is
    factor = torch.where(mean > 1e-3, plain / mean.clamp_min(1e-3), torch.ones_like(mean))
    return fine * factor


def horizontal_texture(left: torch.Tensor) -> torch.Tensor:
    """g, B x 1 x H x W: the local mean (7 x 7 box) of |d/dx| of each left view's grey (BGR
    0..255 in, Sobel / 8: grey levels per pixel), the horizontal structure a matcher finds its
    match by; the borders are replicated."""
    blue, green, red = left[:, 0:1], left[:, 1:2], left[:, 2:3]
    grey = 0.114 * blue + 0.587 * green + 0.299 * red
    sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]],
                         dtype=grey.dtype, device=grey.device).reshape(1, 1, 3, 3) / 8.0
    slope = F.conv2d(F.pad(grey, (1, 1, 1, 1), mode="replicate"), sobel).abs()
    return F.avg_pool2d(F.pad(slope, (3, 3, 3, 3), mode="replicate"), 7, stride=1)


def texture_weights(left: torch.Tensor, labels: torch.Tensor, threshold: float) -> torch.Tensor:
    """``--target-texture``'s per-pixel L1 weights of target crops (B x 1 x H x W): min(1, g / T)
    (g ``horizontal_texture``, T = ``threshold`` grey levels), divided by its mean over each
    crop's labelled pixels (finite ``labels``), so that each crop's L1 keeps its total weight
    and moves it to its textured pixels. Why (docs/RESULTS.md, "The teacher against its
    students"): on the phone test split the labels D beat the students' PSNR on the textured
    pixels (8-16 grey levels: +0.27 against +0.14 dB over the start) and not on the flat ones,
    where the students are the better. A crop with no texture on its labels keeps weight 1."""
    share = (horizontal_texture(left) / threshold).clamp(max=1.0)
    labelled = torch.isfinite(labels).flatten(1)
    mean = ((share.flatten(1) * labelled).sum(dim=1)
            / labelled.sum(dim=1).clamp(min=1)).reshape(-1, 1, 1, 1)
    return torch.where(mean > 1e-6, share / mean.clamp(min=1e-6), torch.ones_like(share))


def sgbm_checked(fine: torch.Tensor, matched: torch.Tensor, threshold: float) -> torch.Tensor:
    """``fine`` (the mapped D of ``--pseudo-level sgbm``, B x 1 x H x W) with NaN where
    StereoSGBM's disparity ``matched`` (the same pairs' ``sgbm_disparity``, NaN where it has
    none) differs from it by more than ``threshold`` pixels. The matcher has no learnt prior: where it is sure and
    disagrees grossly, D is most often the wrong one (on 64 of make demo's phone training
    crops, looked at with their hidden truth afterwards: 5% of the pixels lose their label, and
    the labels' 3-px error falls from 5.8% to 3.6%, from 20.6% to 13.3% between 16 and 24 px;
    docs/RESULTS.md, "D against StereoSGBM"). The L1 ignores NaN targets."""
    matched = matched.to(fine.device)
    has = torch.isfinite(matched) & (matched > 0)
    wrong = has & ((fine - matched).abs() > threshold)
    return torch.where(wrong, torch.full_like(fine, float("nan")), fine)


def left_right_checked(model, left: torch.Tensor, right: torch.Tensor, fine: torch.Tensor,
                       zoom: float, threshold: float, level: str = "zoomed",
                       max_disparity: int = 64) -> torch.Tensor:
    """``fine`` (the left view's D, B x 1 x H x W) with NaN where it fails a left-right check.

    The right view's D is eq. (1) on the mirrored, swapped pair (flip(right), flip(left)), whose
    positive disparity, flipped back, is the right view's. A left pixel x keeps D(x) where its
    match lies inside the right image and the two views' D agree within ``threshold`` pixels
    there (``zole.baselines.ad_census.left_right_consistency``, the check of the AD-Census
    proxy). Occluded pixels and mismatches fail, which is where the zoomed D is most often
    wrong; the L1 (``WeightedL1Loss``) ignores NaN targets.
    """
    mirrored = pseudo_ground_truth(model, right.flip(-1), left.flip(-1), zoom, level,
                                   max_disparity).flip(-1)
    keep = torch.stack([torch.from_numpy(left_right_consistency(d[0].cpu().numpy(), m[0].cpu().numpy(),
                                                                threshold))
                        for d, m in zip(fine, mirrored)]).unsqueeze(1).to(fine.device)
    return torch.where(keep, fine, torch.full_like(fine, float("nan")))


def make_step(run: ZoleRun, model, ddp_model, stream: BatchStream, dist_info,
              teacher: Optional[ZoomTeacher] = None):
    """The loss of one iteration of Algorithm 1 (one function for every mode). ``ddp_model``:
    the module the training forward goes through, ``model`` or its DistributedDataParallel
    wrapper; the preprocessing uses ``model`` itself, and D the ``teacher``'s network
    (default: ``ZoomTeacher(model, run.zole.teacher_every)``)."""
    cfg = run.zole
    teacher = teacher if teacher is not None else ZoomTeacher(model, cfg.teacher_every)
    graph = dataclasses.asdict(cfg.graph)
    device = dist_info.device

    uses_d = cfg.mode in ("zole", "zole-s")

    def step(iteration):
        # Asked at every iteration, target pairs in the batch or not, so that the teacher's
        # copy is taken at the first iteration of its block, not at the next batch needing D.
        d_weights = teacher.at(iteration) if uses_d else None
        batch = stream.batch(iteration)
        left, right = batch["left"].to(device), batch["right"].to(device)
        is_target = (~batch["is_synthetic"]).to(device)
        target = batch["disp"].to(device)
        diverged = None
        guide = None
        if cfg.mode == "tonioni" and "proxy" in batch:
            target[is_target] = batch["proxy"].to(device)[is_target]
        elif uses_d and bool(is_target.any()):
            # StereoSGBM once, for both the SGBM line and the check against it
            matched = (sgbm_disparity(left[is_target], right[is_target], run.proxy_max_disparity)
                       if cfg.sgbm_disagreement > 0 else None)
            # Eq. (1), no gradient: the zoomed pseudo ground truth D, from the teacher's weights.
            fine = pseudo_ground_truth(d_weights, left[is_target], right[is_target],
                                       cfg.zoom, cfg.pseudo_level, run.proxy_max_disparity,
                                       sgbm=matched)
            # the SGBM levels leave the pairs that SGBM contradicts without a label (all NaN);
            # with every other level a NaN in D is a divergence
            labelled = torch.ones(fine.shape[0], dtype=torch.bool, device=fine.device)
            if cfg.pseudo_level in SGBM_LEVELS:
                labelled = ~torch.isnan(fine).flatten(1).all(dim=1)
            if not all_finite([fine[labelled]]):
                diverged = "the zoomed pseudo ground truth D (eq. 1)"
            # the graph Laplacians are built from the whole D of each labelled pair; the L1
            # sees only checked pixels
            guide = fine
            if cfg.pseudo_check > 0 and diverged is None:
                fine = left_right_checked(d_weights, left[is_target], right[is_target],
                                          fine, cfg.zoom, cfg.pseudo_check, cfg.pseudo_level,
                                          run.proxy_max_disparity)
            if matched is not None and diverged is None:
                fine = sgbm_checked(fine, matched, cfg.sgbm_disagreement)
            target[is_target] = fine
        model.train()
        predictions = ddp_model(model.preprocess(left, "left"), model.preprocess(right, "right"))
        pred = full_resolution(predictions[-1], left.shape[-2:])
        if diverged is None and not all_finite([pred]):
            diverged = "the prediction S"
        # Every rank decides here, at the same point of the step, so that the collectives
        # below (_share) stay matched; WeightedL1Loss and GraphLaplacian would refuse the values.
        if dist_info.all_sum(0.0 if diverged is None else 1.0):
            return {"loss": pred.sum() * float("nan"), "diverged": diverged or "a value on another process"}
        weight = torch.where(is_target, torch.full_like(is_target, cfg.target_weight, dtype=pred.dtype),
                             torch.full_like(is_target, cfg.synthetic_weight, dtype=pred.dtype))
        if cfg.target_texture > 0 and bool(is_target.any()):
            weight = weight.reshape(-1, 1, 1, 1).expand_as(pred).clone()
            weight[is_target] = weight[is_target] * texture_weights(
                left[is_target], target[is_target], cfg.target_texture)
        l1 = weighted_l1_loss(pred, target, weight)
        valid = float(torch.isfinite(target).sum())
        loss = l1 * _share(dist_info, valid)
        out = {"l1": l1.detach()}
        if cfg.synthetic_loss == "multiscale":
            coarse = coarse_synthetic_loss(predictions, target, ~is_target, cfg.synthetic_weight)
            if coarse is not None:
                term, count = coarse
                out["coarse"] = term.detach()
                loss = loss + term * _share(dist_info, count)
        n_target = int(is_target.sum())
        if cfg.mode == "zole":
            n_graph = int(labelled.sum()) if n_target else 0
            if n_graph:
                # S(P; Theta(k)) is this forward, detached: no second forward.
                current = pred[is_target][labelled]
                lap = graph_laplacian_loss(current, left[is_target][labelled], current.detach(),
                                           guide[labelled], **graph)
                if cfg.graph_normalization == "pixel":
                    lap = lap / float(cfg.graph.patch_size ** 2)
            else:
                lap = pred.sum() * 0.0
            out["graph"] = lap.detach()
            loss = loss + cfg.graph_weight * lap * _share(dist_info, float(n_graph))
        if n_target and cfg.mode != "dispnetc-80":
            # The drift monitor (cf. tools/check_premise.py's drift test): the mean disparity of
            # S and of its target (D, or the proxy) on this batch's target pairs, in pixels.
            goal = target[is_target]
            goal = goal[torch.isfinite(goal)]
            if goal.numel():
                out["target_mean_s"] = pred[is_target].detach().mean()
                out["target_mean_d"] = goal.mean()
        out["loss"] = loss
        out["target_pairs"] = torch.tensor(float(n_target))
        return out

    return step


def coarse_synthetic_loss(predictions, target: torch.Tensor, is_synthetic: torch.Tensor,
                          weight: float):
    """``--synthetic-loss multiscale``'s extra term: pretraining's coarse L1 terms
    (``DISPNET_LOSS_WEIGHTS`` on predict_flow6 .. predict_flow2, each against the truth
    brought to its size by Downsample) on the batch's synthetic pairs, times ``weight`` (the
    synthetic pairs' 1.2). (term, valid synthetic truth pixels at full size) or None where
    the batch holds no synthetic pair."""
    if not bool(is_synthetic.any()):
        return None
    truth = target[is_synthetic]
    term, _ = multiscale_l1_loss([prediction[is_synthetic] for prediction in predictions[:-1]],
                                 truth, DISPNET_LOSS_WEIGHTS[:-1])
    return term * weight, float(torch.isfinite(truth).sum())


def zole_learning_rate(cfg: ZoleConfig):
    """The learning rate of each iteration under ``cfg.lr_policy``."""
    if cfg.lr_policy == "cosine":
        return lambda it: cosine_learning_rate(cfg.solver.lr, it, cfg.iterations)
    return lambda it: cfg.solver.lr


def _photometric(metrics: dict) -> dict:
    """The paper's validation criterion: PSNR (and SSIM) of the synthesised left image."""
    return {"psnr": metrics["psnr"], "ssim": metrics["ssim"]}


def train_zole(run: ZoleRun, argv=None, stop_after: Optional[int] = None, progress: bool = True):
    """Run Algorithm 1; returns (model, RunResult). Writes OUT/{config.json, command.sh,
    log.jsonl, validation.jsonl, best.pt, last.pt} and, once it finishes, adapted.pt
    (``write_adapted``). The flags and OUT are checked first
    (``RunFolder``: a run already there needs --resume or --overwrite)."""
    _check(run)
    model, result = launch(run, run.zole.batch_size, lambda dist_info: _parts(run, dist_info),
                           argv=argv, outputs=REPORT_FILES, stop_after=stop_after,
                           progress=progress, resumable=ZOLE_RESUMABLE)
    if not result.stopped_early and int(os.environ.get("RANK", "0")) == 0:
        write_adapted(run)
    return model, result


def blended_weights(start: Dict[str, torch.Tensor], adapted: Dict[str, torch.Tensor],
                    share: float) -> Dict[str, torch.Tensor]:
    """(1 - share) x ``start`` + share x ``adapted``, entry by entry (two state_dicts of the
    same network); entries that are not floating point (counters) are ``adapted``'s. Fine-tuning
    from ``start`` with a small rate stays in one basin, so the blend is a network in between:
    WiSE-FT's weight-space ensemble (Wortsman et al., CVPR 2022), which keeps more of what the
    start model knew of the source domain for part of the adaptation."""
    if start.keys() != adapted.keys():
        raise ValueError("the two networks' weights have different entries: not the same network")
    return {name: (1 - share) * start[name] + share * value if value.is_floating_point() else value
            for name, value in adapted.items()}


def write_adapted(run: ZoleRun) -> str:
    """OUT/adapted.pt (atomically): best.pt (last.pt in a run with no validation) blended with
    the start model by ``--blend`` (``blended_weights``; 1: best.pt's weights), with best.pt's
    metadata and the blend recorded. Returns its path."""
    out = os.path.join(run.out, "best.pt")
    if not os.path.isfile(out):
        out = os.path.join(run.out, "last.pt")
    contents = read_checkpoint(out)  # read once: the weights and their metadata
    weights, share = contents["state_dict"], run.zole.blend
    if share != 1:
        weights = blended_weights(load_checkpoint(run.checkpoint).state_dict(), weights, share)
    adapted = model_with_weights(contents["config"], weights, out)
    metadata = dict(contents.get("metadata") or {})
    metadata.update({"blend": share, "blended_from": os.path.basename(out),
                     "blended_with": run.checkpoint or DEFAULT_CHECKPOINT.name})
    path = os.path.join(run.out, ADAPTED)
    save_checkpoint(path, adapted, metadata)
    return path


def _parts(run: ZoleRun, dist_info) -> RunParts:
    cfg = run.zole
    if dist_info.is_main:
        _warn(run)
    model = make_trainable(load_checkpoint(run.checkpoint, map_location=dist_info.device))
    train, shuffle, val = _datasets(run)
    stream = BatchStream(train, cfg.batch_size, _draw_seed(run), shuffle=shuffle,
                         rank=dist_info.rank, world_size=dist_info.world_size,
                         workers=run.workers, end=cfg.iterations)
    optimizer = build_optimizer(model, cfg.solver)
    mode = "Tonioni et al. 2017-style baseline" if cfg.mode == "tonioni" else "Zoom and Learn, Algorithm 1"
    metadata = {
        "source": f"{run.checkpoint or DEFAULT_CHECKPOINT.name} adapted to {run.target}"
                  f"{' ' + run.target_root if run.target_root else ''}",
        "training": f"{cfg.mode} ({mode}), tools/train_zole.py",
    }
    teacher = ZoomTeacher(model, cfg.teacher_every)
    return RunParts(model, optimizer, lambda ddp_model: make_step(run, model, ddp_model, stream, dist_info, teacher),
                    cfg.iterations, zole_learning_rate(cfg),
                    validate=lambda: _photometric(evaluate(finite_predictions(model_predictor(model, scale=cfg.test_scale)), val)),
                    val_every=cfg.val_every, best_key="psnr", higher_is_better=True,
                    metadata=metadata, description=cfg.mode, step_state=teacher, close=stream.close,
                    average=cfg.weight_average)


__all__ = ["ZoleRun", "ADAPTED", "ZOLE_RESUMABLE", "DEFAULT_PRESET", "REPORT_FILES", "blended_weights", "write_adapted", "coarse_synthetic_loss", "cpu_preset", "num_test_pairs", "presets",
           "add_arguments", "resolve_run", "train_zole", "make_step", "pseudo_ground_truth",
           "left_right_checked", "sgbm_checked", "zole_learning_rate", "photometric_level", "PHOTOMETRIC_SCALES", "sgbm_calibrated", "sgbm_disparity",
           "l1_line", "SGBM_MIN_COVERAGE", "SGBM_SLOPES", "SGBM_MIN_AGREEMENT",
           "SGBM_AGREEMENT_PIXELS", "ZoomTeacher"]
