#!/usr/bin/env python
"""Pretrain DispNetC on synthetic data with the Caffe recipe (six-scale L1, Adam, multistep).

The default is --preset cpu, the shipped checkpoint's recipe sized for a 2-core machine,
whatever other flags are given; --preset paper is the published recipe (1.2M iterations).
A run already in --out is continued with --resume (only the schedule, --iterations and
--lr-steps, and --val-every, --threads, --workers, --device may change: that is how a time-limited run is
shortened) or started afresh with --overwrite. Ctrl-C or SIGTERM saves last.pt (exit 130, 143).

    python tools/pretrain.py --out runs/pretrain                  # the shipped model's recipe
    python tools/pretrain.py --out runs/pretrain --resume --iterations 4400 --lr-steps 4000 4200
    torchrun --nproc_per_node 4 tools/pretrain.py --preset paper --out runs/ft3d \\
        --dataset flyingthings3d --root FT3D
"""
import argparse

from zole.cli import run_cli
from zole.training.pretrain import add_arguments, pretrain, resolve_run


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    run = resolve_run(args)
    result = pretrain(run, argv=["tools/pretrain.py"] + list(argv))
    state = "stopped (last.pt saved; continue with --resume)" if result.stopped_early else "finished"
    print(f"pretraining {state} at iteration {result.iteration}; best validation EPE {result.best_metric}")
    return result.exit_code


if __name__ == "__main__":
    run_cli(main)
