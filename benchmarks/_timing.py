"""Wall-clock timing shared by the benchmark scripts (imported as ``from _timing import median_time``;
a script run as ``python benchmarks/<script>.py`` has its own folder on sys.path)."""
import statistics
import time

import torch


def _synchronize() -> None:
    # CUDA kernels run asynchronously: wait for them so the clock measures the work itself.
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def median_time(fn, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls, after ``warmup`` untimed calls
    (first calls allocate and pick kernels)."""
    if repeats < 1:
        raise ValueError(f"median_time needs repeats >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    _synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)
