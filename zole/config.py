"""Every hyper-parameter of the Caffe recipe and of the paper, defined once.

Tools derive their command-line flags from these dataclasses and tests check the
reference prototxts in ``prototxt_ref/`` against them, so code and reference cannot drift.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Tuple

# Multi-scale L1 of DispNetC's train.prototxt: loss6 .. loss1 (predict_flow6 .. predict_flow1).
DISPNET_LOSS_WEIGHTS: Tuple[float, ...] = (0.2, 0.2, 0.2, 0.2, 0.2, 1.0)


@dataclass
class ComputeOptions:
    """Where a tool computes: the --device and --threads of every tool that runs a network
    (inherited by the tools' settings dataclasses and by the trainers' ``RunOptions``)."""

    device: str = field(default="auto", metadata={"help": "torch device: auto, cpu, cuda, cuda:N"})
    threads: int = field(default=0, metadata={"help": "CPU threads of torch (and onnxruntime) (0: their "
                                                       "default; 1 is fastest on a machine whose cores "
                                                       "are busy)"})


@dataclass
class AdamConfig:
    """Caffe's Adam solver as in DispNetC's solver.prototxt (momentum = beta1, momentum2 = beta2,
    delta = eps, weight_decay applied as L2 on the blobs whose decay_mult is 1)."""

    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-4
    weight_decay: float = 4e-4


@dataclass
class PretrainConfig:
    """Supervised DispNetC training on synthetic data (Mayer et al., CVPR 2016)."""

    batch_size: int = 4
    crop: Tuple[int, int] = (384, 768)  # height, width of the training crops
    iterations: int = 1_200_000
    lr_steps: Tuple[int, ...] = (200_000, 350_000, 500_000, 650_000, 800_000)
    lr_gamma: float = 0.5
    loss_weights: Tuple[float, ...] = DISPNET_LOSS_WEIGHTS
    solver: AdamConfig = field(default_factory=AdamConfig)


@dataclass
class GraphConfig:
    """GraphLaplacianLayer parameters (paper, Section 4.2)."""

    patch_size: int = 20
    alpha: float = 0.2
    w_left: float = 0.3
    w_curr: float = 1.0
    w_fine: float = 0.8
    min_degree: int = 4


# Training modes of tools/train_zole.py: the paper's method, its two ablations (Section 5.1)
# and the Tonioni et al. (ICCV 2017)-style baseline (zole.training.proxy).
ZOLE_MODES: Tuple[str, ...] = ("zole", "zole-s", "dispnetc-80", "tonioni")
# fixed: the paper's constant rate; cosine: lr x (1 + cos(pi t / T)) / 2 over the run's T
# iterations (Loshchilov & Hutter's SGDR schedule without restarts; not in the paper)
LR_POLICIES: Tuple[str, ...] = ("fixed", "cosine")
# The synthetic pairs' L1 in Algorithm 1: final: on the full-resolution S alone (the paper);
# multiscale: plus pretraining's coarse terms, predict_flow6 .. predict_flow2 at
# DISPNET_LOSS_WEIGHTS (not in the paper).
SYNTHETIC_LOSSES: Tuple[str, ...] = ("final", "multiscale")
# How the graph term is weighed against the per-pixel L1 (zole.training.zole_train).
GRAPH_NORMALIZATIONS: Tuple[str, ...] = ("patch", "pixel")
# The level of the zoomed pseudo ground truth D (ZoleConfig.pseudo_level).
PSEUDO_LEVELS: Tuple[str, ...] = ("zoomed", "unzoomed", "photometric", "sgbm", "sgbm-scale")
# How the batches mix target and synthetic pairs (zole.data.mixed.MixedStereo).
BATCH_MIXES: Tuple[str, ...] = ("fraction", "list")
# The phone experiment's training pairs (Sec. 5.1): N_dom = 1900 target, N_syn = 8000
# synthetic. Algorithm 1 shuffles them into one list, so a batch is 1900 / 9900 = 0.19 target.
PAPER_TARGET_FRACTION: float = 1900 / (1900 + 8000)
# The phone pairs are 768 x 768 for training and "fed to the CNN at a fixed resolution of
# 1024 x 1024" for validation and testing (Sec. 5.1): 4/3 of the training pairs' size.
PAPER_TEST_SCALE: float = 1024 / 768


@dataclass
class ZoleConfig:
    """Algorithm 1 of the paper with its published values (Section 5.1)."""

    mode: str = field(default="zole", metadata={
        "choices": ZOLE_MODES,
        "help": "zole: the paper; zole-s: no graph term; dispnetc-80: synthetic pairs only; "
                "tonioni: L1 to AD-Census disparities that pass the left-right check"})
    iterations: int = 10_000
    batch_size: int = 6
    zoom: float = 1.5
    crop: Tuple[int, int] = (640, 640)
    val_every: int = 500
    graph_weight: float = 1.5
    # pixel is the default by measurement (docs/RESULTS.md, "make demo and the graph normalisation"):
    # on the phone domain patch degraded the model from the first validation on, pixel's
    # best.pt beat the start and ZOLE-S
    graph_normalization: str = field(default="pixel", metadata={
        "choices": GRAPH_NORMALIZATIONS,
        "help": "pixel: graph_weight x the mean of s^T L s over patches divided by the patch's "
                "pixel count, the balance of eq. (4) with the per-pixel L1; patch: without the "
                "division (the literal 1.5 x GraphLaplacianLayer, 400x stronger)"})
    # 0 (never refreshed: D from the start model all run) is the default by measurement
    # (docs/RESULTS.md, "The teacher's refresh"): with D from the current weights (1,
    # Algorithm 1 as printed) target-only self-training collapses on the phone domain (mean
    # disparity 0.68x in 30 iterations at r = 1.5), with D's weights fixed it does not (1.07x);
    # in make demo's run with batch seeds 0, 1 and 2, refreshes every 60 iterations walk the
    # student down with D (phone 3-px at 360: 28.7%, 24.1%, 29.4%) where D from the start
    # model ends at 16.1%, 19.5%, 20.2%, with a higher validation PSNR at every seed.
    teacher_every: int = field(default=0, metadata={
        "help": "iterations between refreshes of the weights that compute the zoomed pseudo "
                "ground truth D (eq. 1): 1 is Algorithm 1 as printed (D from the current "
                "weights, every iteration); N > 1 keeps D's weights Theta(k) fixed for N "
                "iterations, eq. (3)'s iteration k solved by N steps; 0 never refreshes them "
                "(D from the start model for the whole run)"})
    pseudo_level: str = field(default="zoomed", metadata={
        "choices": PSEUDO_LEVELS,
        "help": "zoomed: D as eq. (1) gives it; unzoomed: D multiplied, per pair, by mean(S) / "
                "mean(D) of the same weights at r = 1, so that D keeps what the zoom resolves "
                "but not the level it shifts; photometric: D multiplied, per pair, by the factor "
                "in 0.7..1.4 whose warp of the right view gives the best PSNR of the left view, "
                "the level read from the images; sgbm: D mapped, per pair, by the line a D + b "
                "that fits StereoSGBM's disparity of the pair in L1, level and spread from a "
                "matcher with no learnt prior; sgbm-scale: the same with b = 0, a scale alone, "
                "so that SGBM's over-estimate of small disparities does not lift them "
                "(options; docs/RESULTS.md measures them)"})
    pseudo_check: float = field(default=0.0, metadata={
        "help": "left-right check of D in pixels: D is kept at a target pixel only where the "
                "left view's D and the right view's D (eq. 1 on the mirrored, swapped pair) "
                "agree within this many pixels, elsewhere that pixel has no L1 target; 0: off, "
                "eq. (1) as published (measured on the embedded phone domain, docs/RESULTS.md: "
                "it removes most of D's errors but not the run's decline)"})
    sgbm_disagreement: float = field(default=0.0, metadata={
        "help": "with --pseudo-level sgbm or sgbm-scale: a target pixel has no L1 target where "
                "StereoSGBM has a disparity that differs from the mapped D by more than this "
                "many pixels (the graph term still reads the whole D); 0: off (not in the "
                "paper, docs/RESULTS.md)"})
    target_texture: float = field(default=0.0, metadata={
        "help": "texture-weighted target L1: each target pixel's L1 weight in proportion to "
                "min(1, g / T), g the local mean |d/dx| of the left view's grey (grey levels "
                "per pixel, 7 x 7), renormalised to a mean of 1 over each crop's labelled "
                "pixels, so that the target term's total weight stays the same and moves to the "
                "textured pixels, where D is better than its students in PSNR; T in grey levels; "
                "0: off (not in the paper, docs/RESULTS.md)"})
    synthetic_weight: float = 1.2
    target_weight: float = 1.0
    batch_mix: str = field(default="fraction", metadata={
        "choices": BATCH_MIXES,
        "help": "fraction: every block of 100 or more list slots holds exactly "
                "--target-fraction of target pairs, at random places (the paper's share whatever "
                "the pair counts); list: Algorithm 1's shuffled list of all pairs (target share "
                "= num_target / (num_target + num_synthetic))"})
    target_fraction: float = field(default=PAPER_TARGET_FRACTION, metadata={
        "help": "--batch-mix fraction: share of target pairs in the batches, 0 < F < 1 "
                "(the paper's 1900 / (1900 + 8000))"})
    test_scale: float = field(default=PAPER_TEST_SCALE, metadata={
        "help": "validation and test pairs are fed to the network at this times their size "
                "(the paper: 768 -> 1024 = 4/3; then adapted to a multiple of 64)"})
    target_scale: float = field(default=1.0, metadata={
        "help": "target training pairs are resized by this factor before the crops are drawn "
                "(1: as they are, the paper; 1.333 = --test-scale trains the target term at "
                "the scale at which validation and testing feed the network; not in the paper, "
                "measured in docs/RESULTS.md)"})
    synthetic_scale: float = field(default=1.0, metadata={
        "help": "synthetic training pairs are resized by this factor before the crops are "
                "drawn (1: as they are, the paper; 1.333 = --test-scale shows the network the "
                "synthetic disparities at the scale at which the source test split feeds it; "
                "not in the paper, measured in docs/RESULTS.md)"})
    synthetic_loss: str = field(default="final", metadata={
        "choices": SYNTHETIC_LOSSES,
        "help": "final: the synthetic pairs' L1 on the full-resolution S alone, as the target "
                "pairs' (the paper); multiscale: plus pretraining's coarse terms on them, "
                "predict_flow6 .. predict_flow2 against the downsampled truth at 0.2 each, so "
                "that the coarse heads keep the supervision they were trained with (not in the "
                "paper, docs/RESULTS.md)"})
    blend: float = field(default=1.0, metadata={
        "help": "share of the adapted weights in OUT/adapted.pt, the model a run hands on: "
                "adapted.pt = (1 - B) x the start model's weights + B x best.pt's (a "
                "weight-space blend, WiSE-FT: Wortsman et al., CVPR 2022); 1: best.pt's weights "
                "(the paper); 0 < B <= 1 (not in the paper, docs/RESULTS.md)"})
    weight_average: float = field(default=0.0, metadata={
        "help": "validate and keep as best.pt an exponential moving average of the weights, "
                "avg <- A avg + (1 - A) weights after each iteration, started from the start "
                "model (Polyak-Ruppert averaging); 0: the trained weights themselves (the "
                "paper); 0 <= A < 1 (not in the paper, docs/RESULTS.md)"})
    graph: GraphConfig = field(default_factory=GraphConfig)
    solver: AdamConfig = field(default_factory=lambda: AdamConfig(lr=5e-5))
    lr_policy: str = field(default="fixed", metadata={
        "choices": LR_POLICIES,
        "help": "fixed: --lr at every iteration (the paper); cosine: --lr decayed to 0 at the "
                "last iteration along half a cosine (not in the paper, docs/RESULTS.md)"})
