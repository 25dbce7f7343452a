#!/usr/bin/env python
"""Print the ground-truth disparity histogram of a dataset (embedded domains by default).

    python tools/domain_stats.py --dataset synthetic --split test --count 48
    python tools/domain_stats.py --dataset phone --bin 2

The phone domain's ground truth is hidden from training; this tool reads it the way the
evaluation does (``make_ground_truth``).
"""
import argparse

from zole.cli import run_cli


def main(argv):
    import numpy as np
    from tqdm import tqdm

    from zole.data.factory import KINDS, make_dataset, make_ground_truth
    from zole.data.statistics import disparity_histogram

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", choices=KINDS, default="synthetic", help="dataset (default: synthetic)")
    parser.add_argument("--root", default=None, help="dataset root (real datasets)")
    parser.add_argument("--split", choices=("train", "val", "test"), default="test", help="split (default: test)")
    parser.add_argument("--count", type=int, default=48, help="pairs to pool (default: 48)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(320, 320), metavar=("H", "W"),
                        help="image size of the embedded domains (default: 320 320)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the domain (default: 0)")
    parser.add_argument("--bin", type=float, default=None,
                        help="bin width in px (default: a tenth of a quarter of the width)")
    parser.add_argument("--max", type=float, default=None,
                        help="last bin edge in px (default: a quarter of the width)")
    args = parser.parse_args(argv)
    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    size = tuple(args.image_size)
    top = args.max if args.max is not None else size[1] / 4
    width = args.bin if args.bin is not None else top / 10
    if not (top > 0 and width > 0):
        raise ValueError(f"--bin and --max must be > 0, got {width} and {top}")
    dataset = make_dataset(args.dataset, args.split, args.root, args.count, size, args.seed)
    truth = make_ground_truth(args.dataset, dataset, args.split, args.count, size, args.seed)
    if truth is None:
        raise ValueError(f"dataset {args.dataset!r} has no ground truth")
    count = min(args.count, len(truth))
    maps = (truth[i] for i in tqdm(range(count), desc="pairs", unit="pair"))
    histogram = disparity_histogram(maps, np.arange(0.0, top + width / 2, width))
    print(f"{args.dataset} {args.split}, {count} pairs of {size[0]}x{size[1]}:\n")
    print(histogram.markdown())
    return 0


if __name__ == "__main__":
    run_cli(main)
