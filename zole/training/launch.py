"""What every training run shares: its runtime options and its launch.

``RunOptions`` declares the settings of where and how a run runs (OUT, --resume,
--overwrite, --seed, and ``zole.config.ComputeOptions``' --device and --threads) once; ``PretrainRun`` and ``ZoleRun`` inherit
them. ``launch`` performs the set-up steps both trainers need, in this order: distributed
set-up, the run folder (lock, resume and overwrite checks), threads, seed, the trainer's own
parts (``RunParts``, built by the caller), the DistributedDataParallel wrapper, metadata, the
``Trainer``, the resolved config, resume, and the run itself.
"""
from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence

import torch

from zole.cli import to_jsonable, write_resolved_config
from zole.config import ComputeOptions

from .engine import RESUMABLE, Distributed, RunFolder, Trainer, setup_distributed


@dataclass
class RunOptions(ComputeOptions):
    """The runtime options of a training run (the fields of every trainer's run dataclass):
    --device and --threads (``ComputeOptions``), OUT, --resume, --overwrite, --seed and
    --workers."""

    out: str = field(default="runs/train", metadata={"help": "output folder"})
    resume: bool = field(default=False, metadata={"help": "continue the run in OUT from OUT/last.pt; "
                                                          "only the schedule (--iterations, and --lr-steps "
                                                          "where the trainer has one), --val-every, "
                                                          "--threads, --workers, --device and "
                                                          "train_zole.py's --blend may differ "
                                                          "from the run's settings"})
    overwrite: bool = field(default=False, metadata={"help": "start OUT afresh: delete the run it holds (last.pt, "
                                                             "best.pt, the logs and reports) once this one is "
                                                             "set up"})
    seed: int = field(default=0, metadata={"help": "seed of the initialisation, the data order and the crops"})
    workers: int = field(default=1, metadata={"help": "processes that make the coming training batches "
                                                      "(render the pairs, crop, augment) while the "
                                                      "network trains on the current one (0: the "
                                                      "training process makes them); the batches "
                                                      "are the same either way"})


@dataclass
class RunParts:
    """What a trainer builds for ``launch``: the model and its optimizer, the loss of one
    iteration, the schedule and the validation."""

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    # given the module the forward goes through (the model, or its DDP wrapper): the step
    make_step: Callable[[torch.nn.Module], Callable[[int], Dict[str, torch.Tensor]]]
    iterations: int
    learning_rate: Callable[[int], float]
    validate: Optional[Callable[[], Dict[str, float]]]
    val_every: int
    best_key: str
    higher_is_better: bool
    metadata: Dict[str, object]  # "source" and "training"; launch adds the command and recipe
    description: str
    step_state: Optional[object] = None  # the step's own state for last.pt (see Trainer)
    # the decay of the weight average that validation and best.pt read (0: the trained weights)
    average: float = 0.0
    # called when the run ends, however it ends: stops the processes that make the batches
    # (BatchStream.close), which would otherwise hang the interpreter's exit after a stop
    close: Optional[Callable[[], None]] = None


def git_commit() -> str:
    """The commit of this checkout (``+dirty`` with uncommitted changes), or ``unknown``."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=here, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, cwd=here, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def ddp_wrapped(model: torch.nn.Module, dist_info: Distributed) -> torch.nn.Module:
    """``model`` itself on one process, its DistributedDataParallel wrapper on several."""
    if dist_info.world_size == 1:
        return model
    device_ids = [dist_info.device.index] if dist_info.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=device_ids)


def launch(run: RunOptions, batch_size: int, build: Callable[[Distributed], RunParts],
           argv=None, outputs: Sequence[str] = (), stop_after: Optional[int] = None,
           progress: bool = True, resumable: Sequence[str] = RESUMABLE):
    """Set up and run one training run; returns ``(model, RunResult)``. ``run``: the trainer's
    run dataclass (a ``RunOptions``); ``build(dist_info)`` makes its parts once OUT is held,
    the threads set and the seed drawn; ``outputs``: the files besides the run's own that
    --overwrite removes; ``resumable``: the settings a --resume may change. Writes OUT/{config.json, command.sh, log.jsonl, validation.jsonl,
    last.pt, best.pt}."""
    dist_info = setup_distributed(run.device, batch_size)
    with RunFolder(run.out, run.resume, run.overwrite, to_jsonable(run), resumable,
                   outputs=outputs, active=dist_info.is_main,
                   defaults=to_jsonable(type(run)())) as folder:
        if run.threads:
            torch.set_num_threads(run.threads)
        torch.manual_seed(run.seed)
        parts = build(dist_info)
        metadata = dict(parts.metadata)
        metadata.update({"command": " ".join(["python"] + list(sys.argv if argv is None else argv)),
                         "seed": run.seed, "commit": git_commit(), "recipe": to_jsonable(run)})
        trainer = Trainer(parts.model, parts.optimizer, parts.make_step(ddp_wrapped(parts.model, dist_info)),
                          run.out, parts.iterations, parts.learning_rate, validate=parts.validate,
                          val_every=parts.val_every, best_key=parts.best_key,
                          higher_is_better=parts.higher_is_better, metadata=metadata,
                          dist_info=dist_info, progress=progress, description=parts.description,
                          step_state=parts.step_state, average=parts.average)
        folder.begin()
        if dist_info.is_main:
            write_resolved_config(run.out, run, argv)
        try:
            if run.resume:
                trainer.resume()
            return parts.model, trainer.run(stop_after=stop_after)
        finally:
            if parts.close is not None:
                parts.close()


__all__ = ["RunOptions", "RunParts", "launch", "ddp_wrapped", "git_commit"]
