"""``InMemoryCache``: keeps the samples of a deterministic dataset once they are made.

The procedural generators are deterministic from (seed, index), so a pair made once can be
kept: on 2 cores, rendering every pair anew each epoch would starve the network. Put the cache
directly over the generator and under the random crops and augmentation, which stay fresh
per epoch. Memory: about 1 MB per 320 x 320 pair.
"""
from .wrapper import DatasetWrapper


class InMemoryCache(DatasetWrapper):
    def __init__(self, dataset):
        super().__init__(dataset)
        self._samples = {}

    def __getitem__(self, index: int) -> dict:
        sample = self._samples.get(index)
        if sample is None:
            sample = self.dataset[index]
            self._samples[index] = sample
        return dict(sample)
