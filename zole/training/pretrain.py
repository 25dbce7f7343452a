"""Supervised DispNetC pretraining on synthetic data: the recipe of Mayer et al. (CVPR 2016).

Six-scale L1 on NaN-masked, Downsampled ground truth with loss weights 0.2 .. 1.0, NegReLU,
Adam (0.9, 0.999, eps 1e-4), weight decay 4e-4 where the prototxt's decay_mult is 1, and a
multistep schedule: ``prototxt_ref/DispNetC_train.prototxt`` / ``DispNetC_solver.prototxt``.
``--preset cpu``, the default, sizes it for a 2-core machine (the shipped checkpoint's recipe);
``--preset paper`` is the published recipe. The dataclasses' own defaults are the paper's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import torch

from zole.cli import UserError, add_preset_arguments, dataclass_from_arguments, with_leaves
from zole.checkpoint import load_any
from zole.config import PretrainConfig
from zole.data import InMemoryCache, RandomCrop, SyntheticAugment
from zole.data.cache import available_cores
from zole.data.factory import KINDS, make_dataset
from zole.evaluation import evaluate, model_predictor
from zole.models import VIEWS, build_model, compute_channel_mean, make_trainable
from zole.pt_format import model_with_weights

from .engine import all_finite, build_optimizer, finite_predictions, learning_rate
from .launch import RunOptions, RunParts, launch
from .presets import DEFAULT_PRESET, PRETRAIN_PRESETS
from .losses import multiscale_l1_loss
from .stream import BatchStream


@dataclass
class PretrainRun(RunOptions):
    """A pretraining run: the recipe plus the data, model size and bookkeeping."""

    recipe: PretrainConfig = field(default_factory=PretrainConfig)
    arch: str = field(default="DispNetC", metadata={"help": "network", "choices": ("DispNetC", "DispNetS")})
    width: float = field(default=1.0, metadata={"help": "channel width multiplier (1.0: the paper's network)"})
    init: Optional[str] = field(default=None, metadata={"help": "start from the weights and mean of this checkpoint "
                                                                "(.pt, .caffemodel, .caffemodel.h5) instead of a "
                                                                "random initialisation; its network must be --arch "
                                                                "at --width. A fresh optimizer and schedule"})
    dataset: str = field(default="synthetic", metadata={"help": "training data", "choices": KINDS})
    root: Optional[str] = field(default=None, metadata={"help": "dataset root (real datasets)"})
    num_pairs: Optional[int] = field(default=None, metadata={"help": "training pairs (embedded data: how many to make)"})
    image_size: Tuple[int, int] = field(default=(320, 320), metadata={"help": "H W of the embedded data"})
    val_pairs: int = field(default=48, metadata={"help": "synthetic test pairs for validation EPE"})
    val_every: int = field(default=1000, metadata={"help": "iterations between validations"})
    out: str = field(default="runs/pretrain", metadata={"help": "output folder"})
    preset: str = field(default="paper", metadata={"help": "cpu: sized for 2 cores, the shipped checkpoint's recipe; "
                                                           "paper: the published recipe. Other flags override "
                                                           "the preset's values",
                                                   "choices": tuple(PRETRAIN_PRESETS)})


def cpu_preset(run: PretrainRun) -> PretrainRun:
    """``run`` with the cpu preset's values (``zole.training.presets.PRETRAIN_PRESETS``)."""
    return with_leaves(run, PRETRAIN_PRESETS["cpu"])


def presets() -> Dict[str, PretrainRun]:
    return {name: with_leaves(PretrainRun(), values) for name, values in PRETRAIN_PRESETS.items()}


def add_arguments(parser) -> None:
    """The flags of PretrainRun; --help shows the default preset's values and the other's."""
    add_preset_arguments(parser, PretrainRun, presets(), DEFAULT_PRESET)


def resolve_run(args) -> PretrainRun:
    """The preset's values (--preset, default cpu), then every flag given on the command line."""
    base = presets()[getattr(args, "preset", None) or DEFAULT_PRESET]
    return dataclass_from_arguments(PretrainRun, args, base)


def _check(run: PretrainRun) -> None:
    """The flags, before any work: the data alone takes a minute to build."""
    recipe = run.recipe
    for flag, value, least in (("--iterations", recipe.iterations, 1),
                               ("--batch-size", recipe.batch_size, 1),
                               ("--val-every", run.val_every, 0), ("--val-pairs", run.val_pairs, 1),
                               ("--threads", run.threads, 0), ("--workers", run.workers, 0)):
        if value < least:
            raise UserError(f"{flag} must be >= {least}, got {value}")
    if run.num_pairs is not None and run.num_pairs < 1:
        raise UserError(f"--num-pairs must be >= 1, got {run.num_pairs}")
    if not (math.isfinite(run.width) and run.width > 0):
        raise UserError(f"--width must be > 0, got {run.width}")
    if not (math.isfinite(recipe.solver.lr) and recipe.solver.lr > 0):
        raise UserError(f"--lr must be > 0, got {recipe.solver.lr}")
    if any(size < 64 or size % 64 for size in recipe.crop):
        raise UserError(f"--crop {recipe.crop[0]} {recipe.crop[1]}: DispNetC needs positive "
                        f"multiples of 64")
    if run.dataset.startswith("synthetic") and any(c > s for c, s in zip(recipe.crop, run.image_size)):
        raise UserError(f"--crop {recipe.crop[0]} {recipe.crop[1]} is larger than --image-size "
                        f"{run.image_size[0]} {run.image_size[1]}")


def _initial_model(run: PretrainRun):
    """``(model, lineage)``: a random --arch/--width DispNet, or the --init checkpoint's weights
    with its metadata (kept in this run's checkpoints, so that a chain of runs stays a recipe)."""
    if run.init is None:
        return build_model(run.arch, run.width), None
    state_dict, config, metadata = load_any(run.init)
    if config.get("arch") != run.arch or float(config.get("width", 1.0)) != float(run.width):
        raise UserError(f"--init {run.init} holds {config.get('arch')} at width "
                        f"{config.get('width', 1.0)}, not --arch {run.arch} --width {run.width}")
    model = make_trainable(model_with_weights(config, state_dict, run.init))
    return model, {"path": str(run.init), "metadata": dict(metadata)}


def _training_data(run: PretrainRun):
    base = make_dataset(run.dataset, "train", run.root, run.num_pairs, run.image_size, run.seed)
    cached = InMemoryCache(base)
    return cached, RandomCrop(SyntheticAugment(cached, seed=run.seed), run.recipe.crop, seed=run.seed)


def _validation(run: PretrainRun):
    # cached: every validation sees the same pairs, and an embedded pair costs ~0.16 s to render
    return InMemoryCache(make_dataset(run.dataset, "test", run.root, run.val_pairs,
                                      run.image_size, run.seed))


def _disparity_errors(metrics: dict) -> dict:
    """EPE and 3-px error of the synthetic validation pairs (the pretraining's criterion)."""
    return {"epe": metrics["epe"], "3px": metrics["3px"]}


def pretrain(run: PretrainRun, argv=None, stop_after: Optional[int] = None, progress: bool = True):
    """Train and return the Trainer's RunResult; writes OUT/{config.json, command.sh,
    log.jsonl, validation.jsonl, last.pt, best.pt}. The flags and OUT are checked first
    (``RunFolder``: a run already there needs --resume or --overwrite)."""
    _check(run)
    _, result = launch(run, run.recipe.batch_size, lambda dist_info: _parts(run, dist_info, progress),
                       argv=argv, stop_after=stop_after, progress=progress)
    return result


def _parts(run: PretrainRun, dist_info, progress: bool = True) -> RunParts:
    model, lineage = _initial_model(run)
    model = model.to(dist_info.device)
    cached, train_data = _training_data(run)
    embedded = run.dataset.startswith("synthetic")
    if embedded:
        # Every pair rendered up front on all cores (6000 pairs of 320 x 320: 8 minutes on 2),
        # so that the batch workers share this one copy: rendered on demand, the first epoch
        # waited for the renderer (1.1-1.3 s per iteration against 0.2-0.3 s for the step).
        cached.fill(max(1, available_cores() // dist_info.world_size),
                    progress=progress and dist_info.is_main)
    if not run.resume and run.init is None:
        # The per-channel mean of each view's training images (Caffe's img0s_aug and img1s_aug
        # blob 2), one row of model.mean per view.
        count = min(len(cached), 200)
        means = [compute_channel_mean(cached[i][view] for i in range(count)) for view in VIEWS]
        model.mean.copy_(torch.cat(means).to(model.mean))
    optimizer = build_optimizer(model, run.recipe.solver)
    stream = BatchStream(train_data, run.recipe.batch_size, run.seed,
                         rank=dist_info.rank, world_size=dist_info.world_size,
                         workers=run.workers, end=run.recipe.iterations)
    val_data = _validation(run)

    def make_step(ddp_model):
        def step(iteration):
            batch = stream.batch(iteration)
            left = model.preprocess(batch["left"].to(dist_info.device), "left")
            right = model.preprocess(batch["right"].to(dist_info.device), "right")
            model.train()
            predictions = ddp_model(left, right)
            if not all_finite(predictions):  # WeightedL1Loss would refuse them: the guard says why
                return {"loss": torch.tensor(float("nan")), "diverged": "the predictions"}
            loss, terms = multiscale_l1_loss(predictions, batch["disp"].to(dist_info.device),
                                             run.recipe.loss_weights)
            out = {"loss": loss}
            out.update({f"loss{6 - i}": torch.tensor(t) for i, t in enumerate(terms)})
            return out
        return step

    metadata = {
        "source": f"{run.dataset} ({'embedded, ' + 'x'.join(map(str, run.image_size)) if embedded else run.root})",
        "training": "supervised DispNetC pretraining (Mayer et al. recipe), tools/pretrain.py",
    }
    if lineage is not None:
        metadata["initialised_from"] = lineage
    recipe = run.recipe
    return RunParts(model, optimizer, make_step, recipe.iterations,
                    lambda it: learning_rate(recipe.solver.lr, it, recipe.lr_steps, recipe.lr_gamma),
                    validate=lambda: _disparity_errors(evaluate(finite_predictions(model_predictor(model)), val_data)),
                    val_every=run.val_every, best_key="epe", higher_is_better=False,
                    metadata=metadata, description="pretrain", close=stream.close)


__all__ = ["PretrainRun", "DEFAULT_PRESET", "cpu_preset", "presets", "add_arguments", "resolve_run",
           "pretrain"]
