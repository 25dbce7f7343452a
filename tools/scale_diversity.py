#!/usr/bin/env python
"""Scale diversity (the paper's Table 3 and Fig. 3): one model at several input scales.

The 3-px error, EPE and D1 (and PSNR/SSIM) of the model fed at each input resolution or zoom
ratio, over a dataset with ground truth (default: the embedded phone test split and its hidden
ground truth), as a table (``scale_diversity.md``, ``scale_diversity.json``), and the disparity
of one pair at r = 1, 1.5, 2 (``scale_diversity.png``), all in --output.

    python tools/scale_diversity.py --checkpoint runs/pretrain/best.pt --zooms 1 1.25 1.5 2
    python tools/scale_diversity.py --dataset kitti2015 --root KITTI/2015 \\
        --resolutions 896x269 1280x384 1664x499 2048x614 2432x730

All logic is in ``zole.experiments.scale_diversity``.
"""
import argparse
import sys

from zole.cli import add_dataclass_arguments, dataclass_from_arguments, run_cli
from zole.experiments.scale_diversity import ScaleDiversityConfig, run_scale_diversity


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, ScaleDiversityConfig)
    config = dataclass_from_arguments(ScaleDiversityConfig, parser.parse_args(argv))
    run_scale_diversity(config, ["tools/scale_diversity.py"] + list(argv))
    return 0


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
