#!/usr/bin/env python
"""Reproduce the paper's experiments on the embedded domains: Table 1 (every model on the
target and synthetic-80 test splits), Table 3 (scale diversity), Fig. 3 and Fig. 5.

Trains DispNetC-80, ZOLE-S, ZOLE and a Tonioni et al.-style adaptation from the pretrained
model (each in OUT/runs/MODE; a finished run is reused and an interrupted one resumed, so
rerunning the same command after Ctrl-C continues), evaluates them with StereoSGBM and
AD-Census, and writes OUT/results.md (tables, the paper's claims checked, figures, timings)
and OUT/results.json. The same tables replace the section between
<!-- reproduce:PRESET:begin --> and <!-- reproduce:PRESET:end --> of docs/RESULTS.md, the rest
of it kept, when the run is the preset as it is (--results-doc auto); --results-doc PATH
writes them into another document (markers appended when absent), --results-doc none nowhere.

    python tools/reproduce.py                    # --preset cpu: within an hour on 2 cores
    python tools/reproduce.py --preset paper --device cuda --out runs/reproduce_paper
    python tools/reproduce.py --iterations 60 --results-doc notes.md   # an experiment

All logic is in ``zole.experiments.reproduce``.
"""
import argparse
import sys

from zole.cli import add_dataclass_arguments, dataclass_from_arguments, run_cli
from zole.experiments.reproduce import Interrupted, ReproduceConfig, reproduce


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, ReproduceConfig)
    config = dataclass_from_arguments(ReproduceConfig, parser.parse_args(argv))
    try:
        reproduce(config, ["python", "tools/reproduce.py"] + list(argv))
    except Interrupted as stop:
        print(stop, file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
