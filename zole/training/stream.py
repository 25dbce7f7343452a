"""``BatchStream``: the batch of every iteration as a pure function of (seed, iteration).

The stream is the concatenation of epochs; epoch e visits the dataset in the permutation drawn
from (seed, e) (or in the dataset's own order, for ``MixedStereo`` which draws its own list
per epoch: a shuffled list of all pairs, or blocks with a fixed share of target pairs).
Because nothing is carried from one iteration to the next, ``--resume`` continues exactly,
and with several processes rank r takes the entries r, r + world, ... of the global batch, so
the ranks together see the batch one process would see.
"""
from __future__ import annotations

from typing import Dict, List

import numpy as np

from zole.data import collate_stereo


class BatchStream:
    def __init__(self, dataset, batch_size: int, seed: int, shuffle: bool = True,
                 rank: int = 0, world_size: int = 1):
        if len(dataset) == 0:
            raise ValueError("the training dataset is empty")
        if batch_size < world_size or batch_size % world_size:
            raise ValueError(f"batch size {batch_size} must be a multiple of the number of "
                             f"processes {world_size}")
        self.dataset, self.batch_size, self.seed, self.shuffle = dataset, batch_size, seed, shuffle
        self.rank, self.world_size = rank, world_size
        self._epoch, self._order = None, None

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
        samples = []
        for epoch, index in self.indices(iteration):
            self._set_epoch(epoch)
            samples.append(self.dataset[index])
        return collate_stereo(samples)
