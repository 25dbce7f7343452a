#!/usr/bin/env python
"""The premise check of Zoom and Learn: is the zoomed prediction D = (1/r) down_r(S(up_r(P)))
(eq. 1) a better teacher than the plain prediction S, and where does self-training towards it
lead? The go/no-go figure for the adaptation, measured against ground truth.

For each zoom ratio r and each dataset (default: both embedded domains, phone and
synthetic-80), three tables:

1. the fraction of valid pixels where D is closer to the truth than S, the fraction of the
   pixels D moves (|D - S| > --tolerance) that it moves towards the truth, mean(D - S), and
   EPE / 3-px error of S and D;
2. mean prediction / mean truth per ground-truth bin, for S and each D, and each pair's level
   error |log(mean prediction / mean truth)| (median and mean over the pairs, and how many
   pairs D has closer than S): a label off in level per pair makes the student worse;
3. the mean prediction over the pairs before and after --drift-iterations of target-only
   self-training (L1 to D, no ground truth, no synthetic pairs, no graph term; Adam, lr 5e-5),
   for each r and r = 1 as control, with the EPE after.

Printed, and written to --output as premise.md, premise.json, config.json and command.sh.

    python tools/check_premise.py                                   # shipped model, both domains
    python tools/check_premise.py --checkpoint runs/zole/best.pt --zooms 1.5 --pairs 32
    python tools/check_premise.py --dataset kitti2015 --root KITTI/2015 --drift-crop 320 1216

All logic is in ``zole.experiments.premise``.
"""
import argparse
import sys

from zole.cli import add_dataclass_arguments, dataclass_from_arguments, run_cli
from zole.experiments.premise import PremiseConfig, run_premise


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, PremiseConfig)
    config = dataclass_from_arguments(PremiseConfig, parser.parse_args(argv))
    run_premise(config, ["tools/check_premise.py"] + list(argv))
    return 0


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
