"""``BatchStream``: the batch of every iteration as a pure function of (seed, iteration).

The stream is the concatenation of epochs; epoch e visits the dataset in the permutation drawn
from (seed, e) (or in the dataset's own order, for ``MixedStereo`` which draws its own list
per epoch: a shuffled list of all pairs, or blocks with a fixed share of target pairs).
Because nothing is carried from one iteration to the next, ``--resume`` continues exactly,
and with several processes rank r takes the entries r, r + world, ... of the global batch, so
the ranks together see the batch one process would see.

With ``workers`` > 0, that many processes (a ``torch.utils.data.DataLoader``) make the batches
of the coming iterations while the training process computes the current one: rendering the
procedural pairs takes longer than a training step of the CPU presets (0.9 s against 0.5 s per
batch of 4 in ``--preset demo``, 1 thread each), so on two cores it overlaps the two. The
batches are the same with or without workers, since each is a function of its iteration alone.
Each worker keeps its own ``InMemoryCache`` of the pairs it rendered.
"""
from __future__ import annotations

import itertools
import signal
from typing import Dict, List, Optional

import numpy as np
import torch.utils.data

from zole.data import collate_stereo


def _as_is(batch):
    """collate_fn of the prefetching DataLoader: the batch is collated in the worker already."""
    return batch


def _ignore_stop_signals(worker_id: int) -> None:
    """worker_init_fn: Ctrl-C (sent to the whole process group) and SIGTERM are the training
    process's to handle (it stops between iterations and shuts its workers down); a worker that
    died of them would fail the batch the training process waits for."""
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_IGN)


class _Batches(torch.utils.data.Dataset):
    """The stream seen as a dataset indexed by iteration (what the DataLoader's workers read)."""

    def __init__(self, stream: "BatchStream"):
        self.stream = stream

    def __getitem__(self, iteration: int) -> Dict[str, object]:
        return self.stream.make_batch(iteration)


class BatchStream:
    def __init__(self, dataset, batch_size: int, seed: int, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1, workers: int = 0,
                 end: Optional[int] = None):
        """``workers``: processes that make the coming batches ahead (0: ``batch`` makes each
        when asked); ``end``: the first iteration never asked for (the run's length), where
        the workers stop; None: they run until ``close``."""
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        if len(dataset) == 0:
            raise ValueError("the training dataset is empty")
        if batch_size < world_size or batch_size % world_size:
            raise ValueError(f"batch size {batch_size} must be a multiple of the number of "
                             f"processes {world_size}")
        self.dataset, self.batch_size, self.seed, self.shuffle = dataset, batch_size, seed, shuffle
        self.rank, self.world_size = rank, world_size
        self.workers, self.end = workers, end
        self._epoch, self._order = None, None
        self._ahead, self._next = None, None  # the DataLoader's iterator, the iteration it gives next

    def _set_epoch(self, epoch: int) -> None:
        if epoch == self._epoch:
            return
        set_epoch = getattr(self.dataset, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(epoch)
        n = len(self.dataset)
        self._order = (np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle
                       else np.arange(n))
        self._epoch = epoch

    def indices(self, iteration: int) -> List[tuple]:
        """(epoch, dataset index) of this rank's entries of the global batch ``iteration``."""
        n = len(self.dataset)
        positions = range(iteration * self.batch_size + self.rank, (iteration + 1) * self.batch_size,
                           self.world_size)
        out = []
        for p in positions:
            epoch = p // n
            self._set_epoch(epoch)
            out.append((epoch, int(self._order[p % n])))
        return out

    def batch(self, iteration: int) -> Dict[str, object]:
        """This rank's batch of ``iteration``: made ahead by the workers when there are any and
        the iterations are asked in order (the run's loop); asked out of order, the workers
        start again from ``iteration``."""
        if self.workers == 0:
            return self.make_batch(iteration)
        if self._ahead is None or self._next != iteration:
            self.close()
            stop = self.end if self.end is not None and iteration < self.end else None
            positions = itertools.count(iteration) if stop is None else range(iteration, stop)
            loader = torch.utils.data.DataLoader(
                _Batches(self), batch_size=None, sampler=positions, num_workers=self.workers,
                collate_fn=_as_is, worker_init_fn=_ignore_stop_signals, prefetch_factor=2)
            self._ahead, self._next = iter(loader), iteration
        batch = next(self._ahead)
        self._next += 1
        if self.end is not None and self._next >= self.end:
            self.close()
        return batch

    def close(self) -> None:
        """Stop the workers (``batch`` starts them again when asked): the DataLoader's
        iterator shuts them down when it is dropped."""
        self._ahead = None

    def make_batch(self, iteration: int) -> Dict[str, object]:
        """This rank's batch of ``iteration``, made here."""
        samples = []
        for epoch, index in self.indices(iteration):
            self._set_epoch(epoch)
            samples.append(self.dataset[index])
        return collate_stereo(samples)
