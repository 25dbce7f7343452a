"""Throughput of the on-the-fly data generators on ONE core.

    .venv/bin/python benchmarks/bench_data.py [--repeats 5] [--sizes 256 768]

Reports pairs/second of ``SyntheticStereo`` and ``PhoneStereo`` (default camera) at each size,
as the median over ``--repeats`` repeats of a fixed batch of pairs; both by wall clock and by
this process's CPU time (the CPU figure is what one core delivers; on a shared machine the
wall figure also counts time lost to other processes). OpenCV and torch are pinned to one
thread so the figures are per core. Goal: >= 20 synthetic pairs/s at 256 x 256, enough to
feed training from 2 loader workers.
"""
import argparse
import statistics
import time

import cv2
import torch

from zole.data.phone import PhoneStereo
from zole.data.synthetic import SyntheticStereo
from zole.data.augment import SyntheticAugment
from zole.data.crops import RandomCrop


def measure(dataset, count: int, repeats: int):
    """Median (wall pairs/s, CPU pairs/s) over ``repeats`` passes over the first ``count`` pairs
    (different pairs each repeat: index offset, so no cache can help)."""
    walls, cpus = [], []
    for repeat in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        for index in range(repeat * count, (repeat + 1) * count):
            dataset[index]
        walls.append(count / (time.perf_counter() - start_wall))
        cpus.append(count / max(time.process_time() - start_cpu, 1e-9))
    return statistics.median(walls), statistics.median(cpus)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 768])
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    print(f"{'dataset':<34} {'size':>9} {'wall pairs/s':>13} {'cpu pairs/s':>12}")
    for size in args.sizes:
        count = max(2, int(20 * (256 / size) ** 2))
        total = count * args.repeats
        synthetic = SyntheticStereo(total, size, size)
        cases = [
            ("SyntheticStereo", synthetic),
            ("SyntheticStereo ft3d80 filter", SyntheticStereo(total, size, size,
                                                              max_disparity_filter="ft3d80")),
            ("RandomCrop(SyntheticAugment)", RandomCrop(SyntheticAugment(synthetic, seed=1),
                                                        (size * 3 // 4, size * 3 // 4), seed=1)),
            ("PhoneStereo (default camera)", PhoneStereo("train", num_pairs=total, height=size,
                                                         width=size)),
        ]
        synthetic[0]  # warm-up: OpenCV's first calls allocate
        for name, dataset in cases:
            wall, cpu = measure(dataset, count, args.repeats)
            print(f"{name:<34} {size:>4}x{size:<4} {wall:>13.1f} {cpu:>12.1f}")


if __name__ == "__main__":
    main()
