"""The training loop shared by pretraining and Algorithm 1: small named pieces.

- ``setup_distributed``: torchrun's environment -> process group (gloo on CPU, NCCL on GPU).
- ``build_optimizer`` / ``learning_rate``: Caffe's Adam with the prototxt's lr_mult/decay_mult
  groups and its "multistep" policy, computed from the iteration (no scheduler state).
- ``RunFolder``: the output folder of a run, held by one trainer at a time (``train.lock``);
  refuses to mix a new run into an old one (``--resume`` continues it, ``--overwrite`` starts
  it afresh) and a ``--resume`` whose settings would change the result (``RESUMABLE``).
- ``Trainer.run``: iterations, progress bar, JSONL log, validation, best.pt / last.pt,
  exact resume, NaN guard, Ctrl-C and SIGTERM.

Checkpoints are zole checkpoints (``zole.checkpoint``), loadable by every tool; last.pt also
holds the optimizer state and the loop's position under ``training_state``.
"""
from __future__ import annotations

import json
import math
import os
import re
import signal
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, List, Optional, Sequence

import torch
import torch.distributed as dist

from zole.checkpoint import atomic_write, read_checkpoint, save_checkpoint
from zole.cli import TrainingDiverged, UserError, check_writable_output
from zole.config import AdamConfig
from zole.devices import resolve_device
from zole.models import param_groups

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover - tqdm is in requirements.txt
    tqdm = None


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


def setup_distributed(device_name: str = "auto", batch_size: Optional[int] = None) -> Distributed:
    """One process (no torchrun) or the process group torchrun describes in the environment;
    ``batch_size``, if given, must split evenly over the processes (--batch-size is global)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if batch_size is not None and batch_size % world_size:
        raise UserError(f"--batch-size {batch_size} must be a multiple of the {world_size} "
                        f"processes")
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


def cosine_learning_rate(base_lr: float, iteration: int, iterations: int) -> float:
    """base_lr decayed along half a cosine from ``iteration`` 0 to 0 at ``iterations``
    (Loshchilov & Hutter, SGDR, without restarts)."""
    if iterations <= 0:
        raise ValueError(f"iterations must be > 0, got {iterations}")
    progress = min(max(iteration / iterations, 0.0), 1.0)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * progress))


class _StopFlag:
    """SIGINT (Ctrl-C) and SIGTERM (``kill``, a scheduler's time limit) set a flag that the loop
    reads between iterations: a stop never lands in the middle of an optimizer step, so last.pt
    always holds a whole iteration. A second signal gives up at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: Optional[int] = None
        self._previous = {}

    def __enter__(self):
        def handler(signum, frame):
            if self.signal is not None:  # the second signal: give up at once
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                raise SystemExit(128 + signum)
            self.signal = signum

        for number in self.SIGNALS:
            try:
                self._previous[number] = signal.signal(number, handler)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc):
        for number, previous in self._previous.items():
            if previous is not None:
                signal.signal(number, previous)
        return False


@dataclass
class RunResult:
    iteration: int
    stopped_early: bool
    best_metric: Optional[float]
    history: List[dict]
    stop_signal: Optional[int] = None  # the signal that stopped the run (None: stop_after)

    @property
    def exit_code(self) -> int:
        """0 when finished; stopped, 128 + the signal as a shell reports it: 130 for Ctrl-C
        (and ``stop_after``), 143 for SIGTERM."""
        if not self.stopped_early:
            return 0
        return 128 + int(self.stop_signal or signal.SIGINT)


def all_finite(tensors: Iterable[torch.Tensor]) -> bool:
    flags = [torch.isfinite(t.detach()).all() for t in tensors if t.is_floating_point()]
    return bool(torch.stack(flags).all()) if flags else True


class NonFiniteOutput(ArithmeticError):
    """A validation prediction is NaN or inf: the weights have diverged (``Trainer``)."""


def finite_predictions(predict: Callable, what: str = "the validation predictions") -> Callable:
    """``predict`` (a batch predictor), raising NonFiniteOutput on a NaN or inf output: the
    Trainer reports the divergence instead of the metric's error about it."""
    def checked(*args, **kwargs):
        out = predict(*args, **kwargs)
        if not all_finite([out]):
            raise NonFiniteOutput(what)
        return out

    return checked


# -- the output folder -------------------------------------------------------------------------
# What a run writes into OUT, and a second run would overwrite or interleave with.
RUN_FILES = ("last.pt", "best.pt", "log.jsonl", "validation.jsonl")
LOCK_FILE = "train.lock"
# The settings a --resume may change; every other one must be the run's, since it changes the
# result. The schedule (--iterations, --lr-steps) is how a time-limited run is shortened:
# --resume --iterations 4400 --lr-steps 4000 4200 (under train_zole.py's --lr-policy cosine a
# new --iterations reshapes the rest of the decay: the run then ends at rate 0 at the new end).
# --val-every changes when the run validates and checkpoints, never its weights (each batch
# and augmentation is a function of the iteration, and validation draws no random numbers), so
# best.pt is the best of the validations that ran. --threads, --device and --out say where it
# runs (threads and devices change the order of floating-point sums, so the weights agree to rounding, ~1e-10, not bit
# for bit), --workers who makes the batches (the same batches); --preset only picks values,
# and those are compared one by one. A trainer adds its own (train_zole.py: --blend).
RESUMABLE = ("iterations", "lr_steps", "val_every", "threads", "workers", "device", "out",
             "resume", "overwrite", "preset")
_NOT_SETTINGS = ("out", "resume", "overwrite", "preset")
# zole.checkpoint.atomic_write's temporary files: .NAME.PID.HEX.tmp
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.\d+\.[0-9a-f]+\.tmp")


def _flag(key: str) -> str:
    return "--" + key.replace("_", "-")


def _leaf_settings(recipe: dict) -> Dict[str, object]:
    """{field name: value} of a resolved config, nested dataclasses flattened (their field
    names are unique, as the flags derived from them are), JSON-normalised."""
    out = {}
    for key, value in json.loads(json.dumps(recipe)).items():
        if isinstance(value, dict):
            out.update(_leaf_settings(value))
        else:
            out[key] = value
    return out


def recipe_differences(saved: dict, new: dict, resumable: Iterable[str] = RESUMABLE,
                       defaults: Optional[dict] = None) -> List[str]:
    """``--flag A (the run) vs B (now)`` for each setting outside ``resumable`` in which the
    new resolved config differs from the run's. A setting the run did not record (a field
    added since) counts as ``defaults``' value, the resolved config of the same run type at
    its defaults: a new field's default keeps the behaviour from before it, so that is what
    the run ran with. Without ``defaults`` such settings are not compared."""
    def shown(value):
        return " ".join(map(str, value)) if isinstance(value, list) else str(value)

    old, now, allowed = _leaf_settings(saved), _leaf_settings(new), set(resumable)
    if defaults is not None:
        old = {**{k: v for k, v in _leaf_settings(defaults).items() if k in now}, **old}
    return [f"{_flag(key)} {shown(old[key])} (the run) vs {shown(value)} (now)"
            for key, value in now.items() if key not in allowed and key in old and old[key] != value]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:  # a killed process its parent has not reaped yet is gone too
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def rewrite_log(path: str, last_iteration: int) -> None:
    """Keep the rows of a JSONL log up to ``last_iteration``, one per iteration (the latest
    written), in order, and rewrite the file atomically: what a run logged after its last
    checkpoint is not part of the run a --resume continues. Lines cut short by a kill go."""
    if not os.path.isfile(path):
        return
    rows = {}
    with open(path) as handle:
        for line in handle:
            try:
                iteration = int(json.loads(line)["iteration"])
            except (ValueError, KeyError, TypeError):
                continue
            if iteration <= last_iteration:
                rows[iteration] = line.rstrip("\n")
    with atomic_write(path) as temporary:
        with open(temporary, "w") as handle:
            handle.writelines(rows[iteration] + "\n" for iteration in sorted(rows))


class RunFolder:
    """OUT of one training run, held by one trainer at a time.

    Construction checks the flags: OUT a folder that can be written (or created), not both
    --resume and --overwrite. Entering creates OUT, takes OUT/train.lock (created with O_EXCL,
    holding the pid; a lock whose process is gone is taken over), removes the temporary files
    of saves killed half-way, and refuses

    - a new run into a folder that holds one (``RUN_FILES``) without --overwrite; with it,
      ``begin`` removes the old run's files (and ``outputs``) once the new run is set up, so a
      run that cannot start leaves the old one as it was;
    - --resume without OUT/last.pt, or with settings (``recipe``, the resolved config) that
      differ from the run's (the recipe last.pt recorded, else OUT/config.json) in anything
      but ``resumable`` (``defaults``: the run type's config at its defaults, what a setting
      the run did not record is taken to be; ``recipe_differences``).

    Leaving removes the lock, and OUT where this run created it and left nothing in it.
    With ``active`` False (the ranks other than 0) it does nothing.
    """

    def __init__(self, path, resume: bool = False, overwrite: bool = False,
                 recipe: Optional[dict] = None, resumable: Sequence[str] = RESUMABLE,
                 outputs: Sequence[str] = (), active: bool = True,
                 defaults: Optional[dict] = None):
        self.path = os.fspath(path)
        self.resume, self.overwrite, self.recipe = resume, overwrite, recipe
        self.defaults = defaults
        self.resumable, self.files, self.active = tuple(resumable), RUN_FILES + tuple(outputs), active
        self._created = self._locked = False
        if resume and overwrite:
            raise UserError("--resume and --overwrite: give one of them (--resume continues "
                            "the run in --out, --overwrite starts it afresh)")
        if active:
            check_writable_output(self.path, "--out", folder=True)

    @property
    def lock_path(self) -> str:
        return os.path.join(self.path, LOCK_FILE)

    def __enter__(self):
        if not self.active:
            return self
        self._created = not os.path.isdir(self.path)
        os.makedirs(self.path, exist_ok=True)
        try:
            self._lock()
            self._remove_temporaries()
            self._check()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        if self._locked:
            try:
                with open(self.lock_path) as handle:
                    ours = handle.read().strip() == str(os.getpid())
                if ours:
                    os.unlink(self.lock_path)
            except FileNotFoundError:
                pass
            self._locked = False
        if self._created:
            try:
                os.rmdir(self.path)  # only where nothing was written
            except OSError:
                pass
        return False

    # -- the lock -------------------------------------------------------------------------
    def _lock(self) -> None:
        for _ in range(5):
            try:
                descriptor = os.open(self.lock_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._live_holder()
                if holder is not None:
                    raise UserError(f"--out {self.path} is in use by another trainer ({holder}; "
                                    f"lock {self.lock_path}): wait for it to end or choose "
                                    f"another --out") from None
                continue  # a stale lock, removed: take it
            with os.fdopen(descriptor, "w") as handle:
                handle.write(f"{os.getpid()}\n")
            self._locked = True
            return
        raise UserError(f"--out {self.path}: could not take the lock {self.lock_path}")

    def _live_holder(self) -> Optional[str]:
        """Who holds the existing lock, or None once a stale one (its process gone) is removed."""
        try:
            info = os.stat(self.lock_path)
            with open(self.lock_path) as handle:
                text = handle.read().strip()
        except FileNotFoundError:
            return None  # released meanwhile
        if text.isdigit():
            if _pid_alive(int(text)):
                return f"pid {text}"
        elif time.time() - info.st_mtime < 10:  # created, its pid not written yet
            return "a trainer starting"
        try:
            if os.stat(self.lock_path).st_ino == info.st_ino:  # not taken over meanwhile
                os.unlink(self.lock_path)
        except FileNotFoundError:
            pass
        return None

    # -- what the folder holds ------------------------------------------------------------
    def _remove_temporaries(self) -> None:
        """The lock is held, so no save is under way: these are the leftovers of killed ones."""
        for name in os.listdir(self.path):
            match = _TEMPORARY.fullmatch(name)
            if match and match.group("name") in self.files:
                try:
                    os.unlink(os.path.join(self.path, name))
                except FileNotFoundError:
                    pass

    def _check(self) -> None:
        held = [name for name in RUN_FILES if os.path.lexists(os.path.join(self.path, name))]
        last = os.path.join(self.path, "last.pt")
        if self.resume:
            if not os.path.isfile(last):
                raise UserError(f"--resume: {last} does not exist, so there is no run to continue; "
                                f"start one without --resume{' and with --overwrite' if held else ''}")
            self._check_recipe(last)
        elif held and not self.overwrite:
            raise UserError(f"--out {self.path} already holds a run ({', '.join(held)}): continue "
                            f"it with --resume, or start it afresh with --overwrite (which deletes "
                            f"them), or choose another --out")

    def _saved_recipe(self, contents: dict) -> Optional[dict]:
        recipe = (contents.get("metadata") or {}).get("recipe")
        if isinstance(recipe, dict):
            return recipe
        try:
            with open(os.path.join(self.path, "config.json")) as handle:
                recipe = json.load(handle)
        except (OSError, ValueError):
            return None
        return recipe if isinstance(recipe, dict) else None

    def _check_recipe(self, last: str) -> None:
        contents = read_checkpoint(last)
        if not isinstance(contents.get("training_state"), dict):
            raise UserError(f"--resume: {last} holds no training state (a model, not a run's "
                            f"last.pt)")
        saved = self._saved_recipe(contents) if self.recipe is not None else None
        if saved is None:
            return
        differences = recipe_differences(saved, self.recipe, self.resumable, self.defaults)
        if not differences:
            return
        present = _leaf_settings(self.recipe)
        allowed = ", ".join(_flag(k) for k in self.resumable if k in present and k not in _NOT_SETTINGS)
        preset = saved.get("preset")
        hint = (f" (the run used --preset {preset})"
                if preset is not None and preset != self.recipe.get("preset") else "")
        raise UserError(f"--resume: {last} was trained with other settings: "
                        f"{'; '.join(differences)}{hint}. A resume may change only {allowed}; "
                        f"give the run's settings, or start afresh with --overwrite or another --out")

    def begin(self) -> None:
        """--overwrite: remove the old run's files, now that the new run is set up."""
        if not (self.active and self.overwrite):
            return
        for name in self.files:
            path = os.path.join(self.path, name)
            if os.path.isfile(path) or os.path.islink(path):
                os.unlink(path)


class WeightAverage:
    """An exponential moving average of a model's floating-point weights, started from the
    weights it has when made: after each optimizer step, avg <- decay avg + (1 - decay) theta
    (Polyak-Ruppert averaging of the iterates, as in Polyak & Juditsky 1992 and the "mean
    teacher" of Tarvainen & Valpola 2017). With a small rate the iterates wander around a
    minimum; their average sits nearer its middle. ``swapped_in()`` puts the averaged weights
    in the model for a while (validation, best.pt) and the trained ones back afterwards."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not (math.isfinite(decay) and 0 < decay < 1):
            raise ValueError(f"the weight average's decay must be in (0, 1), got {decay}")
        self.model, self.decay = model, decay
        self.weights = {name: value.detach().clone() for name, value in model.state_dict().items()
                        if value.is_floating_point()}

    @torch.no_grad()
    def update(self) -> None:
        live = self.model.state_dict()
        for name, value in self.weights.items():
            value.mul_(self.decay).add_(live[name], alpha=1 - self.decay)

    @contextmanager
    def swapped_in(self):
        trained = {name: value.detach().clone() for name, value in self.model.state_dict().items()}
        self.model.load_state_dict({**trained, **self.weights})
        try:
            yield self.model
        finally:
            self.model.load_state_dict(trained)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "weights": self.weights}

    def load_state_dict(self, state: dict) -> None:
        if state["decay"] != self.decay or state["weights"].keys() != self.weights.keys():
            raise ValueError("the saved weight average is not this run's")
        self.weights = {name: value.detach().clone() for name, value in state["weights"].items()}


class Trainer:
    """Runs ``step`` for iterations [start, iterations) with checkpoints and validation.

    ``step(iteration) -> Dict[str, torch.Tensor]`` computes the losses of one iteration (key
    ``loss`` is minimised, the others are logged; key ``diverged``, a string, says that
    something the step computed - e.g. a pseudo ground truth - is NaN or inf, and what);
    ``validate() -> Dict[str, float]`` returns the validation metrics, ``best_key`` of which is
    maximised (``higher_is_better``) or minimised. Only rank 0 validates and writes.

    The NaN guard: a non-finite loss, a ``diverged`` step or non-finite weights after the
    optimizer step end the run with ``TrainingDiverged`` before anything is saved, so last.pt
    stays the last good checkpoint (and no save ever writes non-finite weights).
    """

    def __init__(self, model, optimizer, step: Callable[[int], Dict[str, torch.Tensor]],
                 out_dir: str, iterations: int, lr_at: Callable[[int], float],
                 validate: Optional[Callable[[], Dict[str, float]]] = None, val_every: int = 0,
                 best_key: Optional[str] = None, higher_is_better: bool = True,
                 metadata: Optional[dict] = None, dist_info: Optional[Distributed] = None,
                 checkpoint_every: int = 100, progress: bool = True, description: str = "train",
                 step_state=None, average: float = 0.0):
        self.model, self.optimizer, self.step = model, optimizer, step
        # average: the decay of an exponential moving average of the weights (0: none)
        self.average = WeightAverage(model, average) if average else None
        # what the step keeps between iterations (state_dict / load_state_dict), saved in
        # last.pt for an exact resume: Algorithm 1's teacher weights
        self.step_state = step_state
        self.out_dir, self.iterations, self.lr_at = out_dir, iterations, lr_at
        self.validate, self.val_every = validate, val_every
        self.best_key, self.higher_is_better = best_key, higher_is_better
        self.metadata = dict(metadata or {})
        self.dist = dist_info or Distributed()
        self.checkpoint_every, self.progress, self.description = checkpoint_every, progress, description
        self.start_iteration, self.best_metric, self.history = 0, None, []
        self.saved_iteration: Optional[int] = None  # of the last good last.pt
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
        if self.average is not None:
            meta["weight_average"] = self.average.decay
        if self.best_metric is not None:
            meta["best_" + self.best_key] = self.best_metric
        return meta

    def _check_weights(self, iteration: int) -> None:
        if not all_finite(self.model.state_dict().values()):
            self._diverged(iteration, "the weights", {})

    def save_last(self, iteration: int) -> None:
        if not self.dist.is_main:
            return
        self._check_weights(iteration)
        state = {"iteration": iteration, "optimizer": self.optimizer.state_dict(),
                 "best_metric": self.best_metric, "history": self.history}
        if self.step_state is not None:
            state["step"] = self.step_state.state_dict()
        if self.average is not None:
            state["average"] = self.average.state_dict()
        save_checkpoint(self.last_path, self.model, self._metadata(iteration),
                        extra={"training_state": state})
        self.saved_iteration = iteration

    def save_best(self, iteration: int) -> None:
        if self.dist.is_main:
            self._check_weights(iteration)
            save_checkpoint(self.best_path, self.model, self._metadata(iteration))

    def resume(self) -> None:
        """Continue from out_dir/last.pt exactly: weights, optimizer, position, best, history;
        log.jsonl and validation.jsonl are cut back to the checkpoint's iteration."""
        if not os.path.isfile(self.last_path):
            raise UserError(f"--resume: no {self.last_path} to resume from")
        contents = read_checkpoint(self.last_path)
        state = contents.get("training_state")
        if not isinstance(state, dict):
            raise UserError(f"{self.last_path} holds no training state to resume from")
        self.model.load_state_dict(contents["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.start_iteration = int(state["iteration"])
        self.saved_iteration = self.start_iteration
        self.best_metric = state["best_metric"]
        self.history = list(state["history"])
        if self.step_state is not None and "step" in state:
            self.step_state.load_state_dict(state["step"])
        if self.average is not None:
            if "average" not in state:
                raise UserError(f"{self.last_path} holds no weight average to resume it from")
            self.average.load_state_dict(state["average"])
        if self.dist.is_main:
            for name in ("log.jsonl", "validation.jsonl"):
                rewrite_log(os.path.join(self.out_dir, name), self.start_iteration)

    # -- the loop ------------------------------------------------------------------------
    def _log(self, row: dict) -> None:
        if self.dist.is_main:
            with open(os.path.join(self.out_dir, "log.jsonl"), "a") as fh:
                fh.write(json.dumps(row) + "\n")

    def _validate(self, iteration: int) -> None:
        if self.validate is None:
            return
        if self.dist.is_main:
            # with a weight average, validation and best.pt read the averaged weights
            with self.average.swapped_in() if self.average is not None else nullcontext():
                try:
                    metrics = {k: float(v) for k, v in self.validate().items()}
                except NonFiniteOutput as error:
                    self._diverged(iteration, str(error), {})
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

    def _diverged(self, iteration: int, what: str, losses: dict, bar=None) -> None:
        """End the run; last.pt is not written, so it stays the last good checkpoint."""
        if bar is not None:
            bar.close()
        values = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items()
                           if torch.is_tensor(v) and v.numel() == 1)
        kept = (f"the last good checkpoint, {self.last_path} (iteration {self.saved_iteration}), "
                f"is kept" if self.saved_iteration is not None else
                f"no checkpoint was saved before it ({self.out_dir} has no last.pt of this run)")
        raise TrainingDiverged(
            f"training diverged at iteration {iteration}: {what} became NaN or inf"
            f"{f' ({values})' if values else ''}; {kept}. Start again with a lower --lr, with "
            f"--overwrite or another --out")

    def _stop_requested(self, stop: _StopFlag) -> bool:
        requested = stop.signal is not None
        if self.dist.world_size > 1:  # every rank stops at the same iteration
            requested = self.dist.all_sum(float(requested)) > 0
        return requested

    def run(self, stop_after: Optional[int] = None) -> RunResult:
        """Train to ``iterations`` (or stop after ``stop_after`` iterations of this call, as a
        Ctrl-C would); returns where it stopped."""
        if self.start_iteration == 0 and self.val_every and self.validate is not None and not self.history:
            self._validate(0)  # the starting point of the validation curve
        bar = None
        if self.progress and self.dist.is_main and tqdm is not None:
            bar = tqdm(total=self.iterations, initial=self.start_iteration, desc=self.description,
                       unit="it", dynamic_ncols=True)
        iteration, stopped, stop_signal = self.start_iteration, False, None
        with _StopFlag() as stop:
            while iteration < self.iterations:
                if self._stop_requested(stop) or (stop_after is not None
                                                  and iteration - self.start_iteration >= stop_after):
                    stopped, stop_signal = True, stop.signal
                    break
                lr = self.lr_at(iteration)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr * group.get("lr_mult", 1.0)
                began = time.perf_counter()
                losses = self.step(iteration)
                what = losses.pop("diverged", None)
                total = losses["loss"]
                if what is None and not bool(torch.isfinite(total.detach()).all()):
                    what = "the loss"
                if self.dist.all_sum(0.0 if what is None else 1.0):
                    self._diverged(iteration, what or "a value on another process", losses, bar)
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                self.optimizer.step()
                if self.dist.all_sum(0.0 if all_finite(self.model.parameters()) else 1.0):
                    self._diverged(iteration, "the weights (in this iteration's optimizer step)",
                                   losses, bar)
                if self.average is not None:
                    self.average.update()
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
        return RunResult(iteration, stopped, self.best_metric, self.history, stop_signal)
