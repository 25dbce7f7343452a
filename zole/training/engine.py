"""The training loop shared by pretraining and Algorithm 1: small named pieces.

- ``setup_distributed``: torchrun's environment -> process group (gloo on CPU, NCCL on GPU).
- ``build_optimizer`` / ``learning_rate``: Caffe's Adam with the prototxt's lr_mult/decay_mult
  groups and its "multistep" policy, computed from the iteration (no scheduler state).
- ``Trainer.run``: iterations, progress bar, JSONL log, validation, best.pt / last.pt,
  exact resume, NaN guard, Ctrl-C.

Checkpoints are zole checkpoints (``zole.checkpoint``), loadable by every tool; last.pt also
holds the optimizer state and the loop's position under ``training_state``.
"""
from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import torch
import torch.distributed as dist

from zole.checkpoint import read_checkpoint, save_checkpoint
from zole.config import AdamConfig
from zole.models import param_groups

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover - tqdm is in requirements.txt
    tqdm = None


class TrainingDiverged(RuntimeError):
    """A loss became NaN or inf; the last good checkpoint is kept."""


@dataclass
class Distributed:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_sum(self, value: float) -> float:
        if self.world_size == 1:
            return value
        tensor = torch.tensor([float(value)], dtype=torch.float64, device=self.device)
        dist.all_reduce(tensor)
        return float(tensor.item())

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
    return torch.device(name)


def setup_distributed(device_name: str = "auto") -> Distributed:
    """One process (no torchrun) or the process group torchrun describes in the environment."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device_name)
    if world_size == 1:
        return Distributed(0, 1, device)
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank, world_size, device)


def build_optimizer(model: torch.nn.Module, solver: AdamConfig) -> torch.optim.Optimizer:
    """Adam of Caffe (momentum beta1, momentum2 beta2, delta eps) on the prototxt's groups:
    weight decay only where decay_mult is 1, deconvolution biases not trained."""
    return torch.optim.Adam(param_groups(model, solver.weight_decay), lr=solver.lr,
                            betas=(solver.beta1, solver.beta2), eps=solver.eps)


def learning_rate(base_lr: float, iteration: int, steps: Sequence[int], gamma: float) -> float:
    """Caffe's "multistep" policy: base_lr * gamma^(number of steps <= iteration)."""
    return base_lr * gamma ** sum(1 for step in steps if iteration >= step)


class _StopFlag:
    """SIGINT sets a flag that the loop reads between iterations: a stop never lands in the
    middle of an optimizer step, so last.pt always holds a whole iteration."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        def handler(signum, frame):
            if self.requested:  # second Ctrl-C: give up at once
                raise KeyboardInterrupt
            self.requested = True

        try:
            self._previous = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            self._previous = None
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


@dataclass
class RunResult:
    iteration: int
    stopped_early: bool
    best_metric: Optional[float]
    history: List[dict]


class Trainer:
    """Runs ``step`` for iterations [start, iterations) with checkpoints and validation.

    ``step(iteration) -> Dict[str, torch.Tensor]`` computes the losses of one iteration (key
    ``loss`` is minimised, the others are logged); ``validate() -> Dict[str, float]`` returns
    the validation metrics, ``best_key`` of which is maximised (``higher_is_better``) or
    minimised. Only rank 0 validates and writes.
    """

    def __init__(self, model, optimizer, step: Callable[[int], Dict[str, torch.Tensor]],
                 out_dir: str, iterations: int, lr_at: Callable[[int], float],
                 validate: Optional[Callable[[], Dict[str, float]]] = None, val_every: int = 0,
                 best_key: Optional[str] = None, higher_is_better: bool = True,
                 metadata: Optional[dict] = None, dist_info: Optional[Distributed] = None,
                 checkpoint_every: int = 100, progress: bool = True, description: str = "train"):
        self.model, self.optimizer, self.step = model, optimizer, step
        self.out_dir, self.iterations, self.lr_at = out_dir, iterations, lr_at
        self.validate, self.val_every = validate, val_every
        self.best_key, self.higher_is_better = best_key, higher_is_better
        self.metadata = dict(metadata or {})
        self.dist = dist_info or Distributed()
        self.checkpoint_every, self.progress, self.description = checkpoint_every, progress, description
        self.start_iteration, self.best_metric, self.history = 0, None, []
        if self.dist.is_main:
            os.makedirs(out_dir, exist_ok=True)

    # -- checkpoints ---------------------------------------------------------------------
    @property
    def last_path(self) -> str:
        return os.path.join(self.out_dir, "last.pt")

    @property
    def best_path(self) -> str:
        return os.path.join(self.out_dir, "best.pt")

    def _metadata(self, iteration: int) -> dict:
        meta = dict(self.metadata)
        meta["iterations_done"] = iteration
        if self.best_metric is not None:
            meta["best_" + self.best_key] = self.best_metric
        return meta

    def save_last(self, iteration: int) -> None:
        if not self.dist.is_main:
            return
        state = {"iteration": iteration, "optimizer": self.optimizer.state_dict(),
                 "best_metric": self.best_metric, "history": self.history}
        save_checkpoint(self.last_path, self.model, self._metadata(iteration),
                        extra={"training_state": state})

    def save_best(self, iteration: int) -> None:
        if self.dist.is_main:
            save_checkpoint(self.best_path, self.model, self._metadata(iteration))

    def resume(self) -> None:
        """Continue from out_dir/last.pt exactly: weights, optimizer, position, best, history."""
        if not os.path.isfile(self.last_path):
            raise FileNotFoundError(f"--resume: no {self.last_path} to resume from")
        contents = read_checkpoint(self.last_path)
        state = contents.get("training_state")
        if not isinstance(state, dict):
            raise ValueError(f"{self.last_path} holds no training state to resume from")
        self.model.load_state_dict(contents["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.start_iteration = int(state["iteration"])
        self.best_metric = state["best_metric"]
        self.history = list(state["history"])

    # -- the loop ------------------------------------------------------------------------
    def _log(self, row: dict) -> None:
        if self.dist.is_main:
            with open(os.path.join(self.out_dir, "log.jsonl"), "a") as fh:
                fh.write(json.dumps(row) + "\n")

    def _validate(self, iteration: int) -> None:
        if self.validate is None:
            return
        if self.dist.is_main:
            metrics = {k: float(v) for k, v in self.validate().items()}
            row = {"iteration": iteration, **metrics}
            value = metrics.get(self.best_key)
            better = value is not None and math.isfinite(value) and (
                self.best_metric is None
                or (value > self.best_metric if self.higher_is_better else value < self.best_metric))
            if better:
                self.best_metric = value
                self.save_best(iteration)
            row["best"] = better
            self.history.append(row)
            with open(os.path.join(self.out_dir, "validation.jsonl"), "a") as fh:
                fh.write(json.dumps(row) + "\n")
        self.dist.barrier()

    def run(self, stop_after: Optional[int] = None) -> RunResult:
        """Train to ``iterations`` (or stop after ``stop_after`` iterations of this call, as a
        Ctrl-C would); returns where it stopped."""
        if self.start_iteration == 0 and self.val_every and self.validate is not None and not self.history:
            self._validate(0)  # the starting point of the validation curve
        bar = None
        if self.progress and self.dist.is_main and tqdm is not None:
            bar = tqdm(total=self.iterations, initial=self.start_iteration, desc=self.description,
                       unit="it", dynamic_ncols=True)
        iteration, stopped = self.start_iteration, False
        with _StopFlag() as stop:
            while iteration < self.iterations:
                if stop.requested or (stop_after is not None
                                      and iteration - self.start_iteration >= stop_after):
                    stopped = True
                    break
                lr = self.lr_at(iteration)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr * group.get("lr_mult", 1.0)
                began = time.perf_counter()
                losses = self.step(iteration)
                total = losses["loss"]
                finite = self.dist.all_sum(0.0 if torch.isfinite(total.detach()).item() else 1.0) == 0
                if not finite:
                    if bar is not None:
                        bar.close()
                    self.save_last(iteration)  # the weights before the bad step are still good
                    terms = {k: float(v.detach()) for k, v in losses.items()}
                    raise TrainingDiverged(
                        f"the loss became non-finite at iteration {iteration} ({terms}); training "
                        f"stopped, the last good checkpoint is {self.last_path}")
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                self.optimizer.step()
                iteration += 1
                row = {"iteration": iteration, "lr": lr,
                       **{k: float(v.detach()) if torch.is_tensor(v) else float(v)
                          for k, v in losses.items()},
                       "seconds": time.perf_counter() - began}
                self._log(row)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{row['loss']:.3f}")
                if self.val_every and (iteration % self.val_every == 0 or iteration == self.iterations):
                    self._validate(iteration)
                    self.save_last(iteration)
                elif iteration % self.checkpoint_every == 0:
                    self.save_last(iteration)
        if bar is not None:
            bar.close()
        self.save_last(iteration)
        self.dist.barrier()
        return RunResult(iteration, stopped, self.best_metric, self.history)
