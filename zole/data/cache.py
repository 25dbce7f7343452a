"""``InMemoryCache``: keeps the samples of a deterministic dataset once they are made.

The procedural generators are deterministic from (seed, index), so a pair made once can be
kept: on 2 cores, rendering every pair anew each epoch would starve the network. Put the cache
directly over the generator and under the random crops and augmentation, which stay fresh
per epoch. Memory: about 1 MB per 320 x 320 pair.

``fill`` makes every pair up front on several processes: then the processes that make the
training batches (``zole.training.stream.BatchStream``'s workers, forked from this one) share
one copy of the pairs instead of each rendering and keeping its own.
"""
import multiprocessing
import os

from .wrapper import DatasetWrapper

try:
    from tqdm import tqdm
except ImportError:  # the runtime-only install
    tqdm = None

_FILLED = None  # the dataset a fill process makes samples of (set by _start_filling)


def _start_filling(dataset) -> None:
    global _FILLED
    _FILLED = dataset


def _make(index: int):
    return _FILLED[index]


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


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

    def __contains__(self, index: int) -> bool:
        return index in self._samples

    def fill(self, processes: int = 0, progress: bool = False, description: str = "rendering pairs") -> None:
        """Make every sample not kept yet, on ``processes`` processes (0: one per available
        core). The samples are the ones ``__getitem__`` makes, as each is a function of its
        index alone."""
        missing = [index for index in range(len(self.dataset)) if index not in self._samples]
        processes = min(processes or available_cores(), len(missing))
        bar = tqdm(total=len(missing), desc=description, unit="pair", dynamic_ncols=True) \
            if progress and tqdm is not None and missing else None
        try:
            if processes <= 1:
                for index in missing:
                    self[index]
                    if bar is not None:
                        bar.update(1)
                return
            with multiprocessing.get_context().Pool(processes, initializer=_start_filling,
                                                    initargs=(self.dataset,)) as pool:
                for index, sample in zip(missing, pool.imap(_make, missing, chunksize=4)):
                    self._samples[index] = sample
                    if bar is not None:
                        bar.update(1)
        finally:
            if bar is not None:
                bar.close()
