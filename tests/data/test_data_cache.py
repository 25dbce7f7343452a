"""InMemoryCache: a sample is made once; fill makes them all, on several processes, equal to
the ones made on demand."""
import numpy as np

from zole.data import InMemoryCache
from zole.data.synthetic import SyntheticStereo


class _Counting:
    def __init__(self, dataset):
        self.dataset, self.calls = dataset, 0

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        self.calls += 1
        return self.dataset[index]


def test_fill_on_processes_keeps_the_samples_made_on_demand():
    make = lambda: SyntheticStereo(num_pairs=5, height=64, width=96, seed=3)  # noqa: E731
    on_demand = InMemoryCache(make())
    counted = _Counting(make())
    filled = InMemoryCache(counted)
    filled[1]  # kept already: fill makes only the others
    filled.fill(processes=2)
    assert counted.calls == 1  # the other four were made in the fill's processes
    assert all(index in filled for index in range(5))
    for index in range(5):
        np.testing.assert_equal(filled[index], on_demand[index])  # NaN == NaN here
    assert counted.calls == 1  # and kept: none made again
