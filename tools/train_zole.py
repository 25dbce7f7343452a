#!/usr/bin/env python
"""Adapt a pretrained DispNetC to a new camera with Zoom and Learn (Algorithm 1).

The default is --preset cpu, whatever other flags are given (--preset paper: the paper's
values): the shipped model is adapted to the embedded phone-like target domain with the
embedded synthetic domain, sized for a 2-core CPU; batches are 0.19 target as in the paper
(--target-fraction, --batch-mix). Then OUT/results.md gets the before/after tables of this run:
target test split - the starting model, best.pt, last.pt and StereoSGBM, PSNR/SSIM of the
synthesised left image, EPE/3-px error from the hidden ground truth, the 3-px error change
relative to the start and the PSNR change in dB; synthetic test split - EPE/3-px error and
their relative change (goal: at most 5% worse). Networks are fed at --test-scale (4/3) times
the pairs' size in validation and test, as the paper feeds its 768 x 768 pairs at 1024 x 1024.
A run already in --out is continued with --resume (only --iterations, --val-every, --threads
and --device may change) or started afresh with --overwrite. Ctrl-C or SIGTERM saves last.pt
(exit 130, 143).

    python tools/train_zole.py                                    # the embedded default
    python tools/train_zole.py --preset paper --target folder --target-root PAIRS \\
        --val folder --val-root VAL_PAIRS --synthetic flyingthings3d-80 --synthetic-root FT3D
    torchrun --nproc_per_node 2 tools/train_zole.py             # DistributedDataParallel
"""
import argparse
import sys

from zole.cli import run_cli


def main(argv):
    from zole.training.zole_train import add_arguments, resolve_run
    from zole.experiments.zole_report import train_and_report

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.add_argument("--no-report", action="store_true", help="skip the before/after evaluation")
    args = parser.parse_args(argv)
    run = resolve_run(args)
    return train_and_report(run, ["tools/train_zole.py"] + list(argv), report=not args.no_report)


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
