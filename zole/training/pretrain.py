"""Supervised DispNetC pretraining on synthetic data: the recipe of Mayer et al. (CVPR 2016).

Six-scale L1 on NaN-masked, Downsampled ground truth with loss weights 0.2 .. 1.0, NegReLU,
Adam (0.9, 0.999, eps 1e-4), weight decay 4e-4 where the prototxt's decay_mult is 1, and a
multistep schedule: ``prototxt_ref/DispNetC_train.prototxt`` / ``DispNetC_solver.prototxt``.
``--preset cpu``, the default, sizes it for a 2-core machine (the shipped checkpoint's recipe);
``--preset paper`` is the published recipe. The dataclasses' own defaults are the paper's.
"""
from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Tuple

import torch

from zole.cli import (UserError, add_preset_arguments, dataclass_from_arguments, to_jsonable,
                      write_resolved_config)
from zole.checkpoint import load_any
from zole.config import PretrainConfig
from zole.data import InMemoryCache, RandomCrop, SyntheticAugment
from zole.data.factory import KINDS, make_dataset
from zole.evaluation import evaluate, model_predictor
from zole.models import VIEWS, build_model, compute_channel_mean, make_trainable
from zole.pt_format import model_with_weights

from .engine import (RESUMABLE, RunFolder, Trainer, all_finite, build_optimizer,
                     finite_predictions, learning_rate, setup_distributed)
from .losses import multiscale_l1_loss
from .stream import BatchStream


@dataclass
class PretrainRun:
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
    seed: int = field(default=0, metadata={"help": "seed of initialisation and data order"})
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda, cuda:N"})
    resume: bool = field(default=False, metadata={"help": "continue the run in OUT from OUT/last.pt; "
                                                          "only --iterations, --lr-steps (the schedule), --val-every, "
                                                          "--threads and --device may differ from the run's settings"})
    overwrite: bool = field(default=False, metadata={"help": "start OUT afresh: delete the run it holds (last.pt, "
                                                             "best.pt, the logs) once this one is set up"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default; 1 is "
                                                       "fastest on a machine whose cores are busy)"})
    preset: str = field(default="paper", metadata={"help": "cpu: sized for 2 cores, the shipped checkpoint's recipe; "
                                                           "paper: the published recipe. Other flags override "
                                                           "the preset's values",
                                                   "choices": ("paper", "cpu")})


def cpu_preset(run: PretrainRun) -> PretrainRun:
    """The recipe of the shipped checkpoint, sized to end well inside a 3-hour session on one
    core of a 2-core machine: DispNetC width 0.25 on 256 x 256 crops of 4000 embedded synthetic
    320 x 320 pairs (the FlyingThings3D-like source domain, disparities up to 80 px), 16k
    iterations of batch 4 (about 0.25 s each at 1 thread), lr 4e-4 (measured: a lower loss
    than Caffe's 1e-4 after 300 iterations, 26.2 against 27.5), halved at 8k, 11k, 13.5k, 15k.
    The paper's schedule (1.2M iterations at 1e-4) is --preset paper."""
    recipe = dataclasses.replace(run.recipe, batch_size=4, crop=(256, 256), iterations=16_000,
                                 lr_steps=(8_000, 11_000, 13_500, 15_000),
                                 solver=dataclasses.replace(run.recipe.solver, lr=4e-4))
    return dataclasses.replace(run, recipe=recipe, width=0.25, num_pairs=4000, val_every=1000,
                               preset="cpu")


# Without --preset a run is the CPU preset's, whatever other flags are given: the same rule as
# tools/train_zole.py (which needs it for `make demo`).
DEFAULT_PRESET = "cpu"


def presets() -> Dict[str, PretrainRun]:
    return {"cpu": cpu_preset(PretrainRun()), "paper": PretrainRun()}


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
                               ("--threads", run.threads, 0)):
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


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, cwd=Path(__file__).resolve().parent,
                               timeout=10).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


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
    dist_info = setup_distributed(run.device, run.recipe.batch_size)
    with RunFolder(run.out, run.resume, run.overwrite, to_jsonable(run), RESUMABLE,
                   active=dist_info.is_main) as folder:
        return _pretrain(run, folder, dist_info, argv, stop_after, progress)


def _pretrain(run: PretrainRun, folder: RunFolder, dist_info, argv, stop_after, progress):
    if run.threads:
        torch.set_num_threads(run.threads)
    torch.manual_seed(run.seed)
    model, lineage = _initial_model(run)
    model = model.to(dist_info.device)
    cached, train_data = _training_data(run)
    if not run.resume and run.init is None:
        # The per-channel mean of each view's training images (Caffe's img0s_aug and img1s_aug
        # blob 2), one row of model.mean per view.
        count = min(len(cached), 200)
        means = [compute_channel_mean(cached[i][view] for i in range(count)) for view in VIEWS]
        model.mean.copy_(torch.cat(means).to(model.mean))
    optimizer = build_optimizer(model, run.recipe.solver)
    stream = BatchStream(train_data, run.recipe.batch_size, run.seed,
                         rank=dist_info.rank, world_size=dist_info.world_size)
    net = model
    if dist_info.world_size > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dist_info.device.index] if dist_info.device.type == "cuda" else None)
    val_data = _validation(run)

    def step(iteration):
        batch = stream.batch(iteration)
        left = model.preprocess(batch["left"].to(dist_info.device), "left")
        right = model.preprocess(batch["right"].to(dist_info.device), "right")
        model.train()
        predictions = net(left, right)
        if not all_finite(predictions):  # WeightedL1Loss would refuse them: the guard says why
            return {"loss": torch.tensor(float("nan")), "diverged": "the predictions"}
        loss, terms = multiscale_l1_loss(predictions, batch["disp"].to(dist_info.device),
                                         run.recipe.loss_weights)
        out = {"loss": loss}
        out.update({f"loss{6 - i}": torch.tensor(t) for i, t in enumerate(terms)})
        return out

    metadata = {
        "source": f"{run.dataset} ({'embedded, ' + 'x'.join(map(str, run.image_size)) if run.dataset.startswith('synthetic') else run.root})",
        "training": "supervised DispNetC pretraining (Mayer et al. recipe), tools/pretrain.py",
        "command": " ".join(["python"] + list(sys.argv if argv is None else argv)),
        "seed": run.seed,
        "commit": git_commit(),
        "recipe": to_jsonable(run),
    }
    if lineage is not None:
        metadata["initialised_from"] = lineage
    trainer = Trainer(model, optimizer, step, run.out, run.recipe.iterations,
                      lambda it: learning_rate(run.recipe.solver.lr, it, run.recipe.lr_steps,
                                               run.recipe.lr_gamma),
                      validate=lambda: _disparity_errors(evaluate(finite_predictions(model_predictor(model)), val_data)),
                      val_every=run.val_every, best_key="epe", higher_is_better=False,
                      metadata=metadata, dist_info=dist_info, progress=progress,
                      description="pretrain")
    folder.begin()
    if dist_info.is_main:
        write_resolved_config(run.out, run, argv)
    if run.resume:
        trainer.resume()
    return trainer.run(stop_after=stop_after)


__all__ = ["PretrainRun", "DEFAULT_PRESET", "cpu_preset", "presets", "add_arguments", "resolve_run",
           "pretrain", "git_commit"]
