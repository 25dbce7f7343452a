#!/usr/bin/env python
"""Pretrain DispNetC on synthetic data with the Caffe recipe (six-scale L1, Adam, multistep).

    python tools/pretrain.py --preset cpu --out runs/pretrain      # the shipped model's recipe
    torchrun --nproc_per_node 4 tools/pretrain.py --out runs/ft3d --dataset flyingthings3d --root FT3D
"""
import argparse

from zole.cli import add_dataclass_arguments, run_cli
from zole.training.pretrain import PretrainRun, pretrain, resolve_run


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, PretrainRun)
    args = parser.parse_args(argv)
    run = resolve_run(args)
    result = pretrain(run, argv=["tools/pretrain.py"] + list(argv))
    state = "stopped (last.pt saved; continue with --resume)" if result.stopped_early else "finished"
    print(f"pretraining {state} at iteration {result.iteration}; best validation EPE {result.best_metric}")
    return 130 if result.stopped_early else 0


if __name__ == "__main__":
    run_cli(main)
