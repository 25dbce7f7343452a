#!/usr/bin/env python
"""Evaluate a model, an ONNX deploy model or a classical matcher on a dataset.

Prints (and with --output writes ``metrics.json``, ``metrics.md``, ``config.json`` and
``command.sh``) every metric the dataset allows: PSNR and SSIM of the left image synthesised
from the right image and the predicted disparity (the paper's photometric criterion, always),
and EPE, 3-px error and KITTI D1 where ground truth exists (the embedded phone domain: its
hidden ground truth). --save-disparity DIR writes each prediction as PFM.

    python tools/evaluate.py --checkpoint runs/zole/best.pt                 # phone test split
    python tools/evaluate.py --checkpoint best.pt --dataset kitti2015 --root KITTI/2015 \\
        --resolution 1280x384 --batch-size 1
    python tools/evaluate.py --model zole.onnx --dataset folder --root PAIRS --resolution 1024x1024
    python tools/evaluate.py --baseline sgbm --max-disparity 64 --output runs/eval_sgbm

--resolution WxH feeds the model at that size (the paper tests phones at 1024x1024 and KITTI at
1280x384) and scales the disparity back; --zoom r is eq. (1), (1/r) down_r(S(up_r(P))). With
neither --checkpoint, --model nor --baseline, the shipped model is evaluated. --output and
--save-disparity are checked before the evaluation starts (writable folders, outside --root).
User errors end in one line on stderr and exit code 2.
"""
import argparse
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Tuple

import torch

from zole.baselines import BASELINES, baseline_predictor, pairwise_predictor
from zole.checkpoint import load_checkpoint
from zole.cli import (UserError, add_dataclass_arguments, check_writable_output,
                      dataclass_from_arguments, run_cli, same_path, write_resolved_config)
from zole.config import ComputeOptions
from zole.data import write_pfm
from zole.data.factory import KINDS, evaluation_data
from zole.devices import resolve_device
from zole.evaluation import evaluate, model_predictor
from zole.report import markdown_table, write_json
from zole.experiments.scale_diversity import (format_resolution, jsonable_metrics,
                                  parse_resolution)
from zole.zoom import rescaled

METRIC_ORDER = ("psnr", "ssim", "epe", "3px", "d1")


@dataclass
class EvaluateConfig(ComputeOptions):
    """Settings of tools/evaluate.py (each field is a flag)."""

    checkpoint: Optional[str] = field(default=None, metadata={"help": "torch model: .pt, .caffemodel, .caffemodel.h5 (default: the shipped zole_dispnetc.pt)"})
    model: Optional[str] = field(default=None, metadata={"help": "ONNX deploy model (tools/export_onnx.py), run with onnxruntime"})
    baseline: Optional[str] = field(default=None, metadata={"help": "classical matcher", "choices": BASELINES})
    dataset: str = field(default="phone", metadata={"help": "dataset to evaluate on", "choices": KINDS})
    root: Optional[str] = field(default=None, metadata={"help": "root of --dataset (real datasets)"})
    split: str = field(default="test", metadata={"help": "train, val or test", "choices": ("train", "val", "test")})
    num_pairs: Optional[int] = field(default=None, metadata={"help": "pairs to evaluate (default: all of the split)"})
    image_size: Tuple[int, int] = field(default=(320, 320), metadata={"help": "H W of the embedded data"})
    seed: int = field(default=0, metadata={"help": "seed of the embedded data"})
    resolution: Optional[str] = field(default=None, metadata={"help": "feed the model at WxH (e.g. 1024x1024, 1280x384) or N (N x N)"})
    zoom: float = field(default=1.0, metadata={"help": "zoom ratio r of eq. (1)"})
    max_disparity: int = field(default=64, metadata={"help": "--baseline: disparities searched, in pixels of the image it sees (after --resolution/--zoom)"})
    batch_size: int = field(default=4, metadata={"help": "pairs per forward pass (1 for datasets of mixed sizes)"})
    output: Optional[str] = field(default=None, metadata={"help": "folder for metrics.json, metrics.md and the resolved config"})
    save_disparity: Optional[str] = field(default=None, metadata={"help": "folder for one PFM disparity per pair"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def make_predictor(config: EvaluateConfig, resolution) -> Tuple[Callable, str]:
    """(batch predictor, row label) of the --checkpoint, --model or --baseline to evaluate."""
    chosen = [flag for flag, value in (("--checkpoint", config.checkpoint),
                                       ("--model", config.model),
                                       ("--baseline", config.baseline)) if value is not None]
    if len(chosen) > 1:
        raise UserError("give one of --checkpoint, --model and --baseline, not "
                        + " and ".join(chosen))
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.model is not None:
        # Imported here: onnxruntime is only needed for ONNX models.
        from zole.onnx_runtime import StereoSession

        session = StereoSession(config.model, threads=config.threads or None)
        # The runtime's own zoom (numpy resampling, as tools/infer_onnx.py runs it): the same
        # disparity as infer_onnx.py gives, bit for bit.
        predict = pairwise_predictor(session.predictor(config.zoom, resolution))
        return predict, Path(config.model).name
    if config.baseline is not None:
        predict = baseline_predictor(config.baseline, max_disparity=config.max_disparity)
        return rescaled(predict, config.zoom, resolution), config.baseline
    model = load_checkpoint(config.checkpoint, map_location=resolve_device(config.device))
    name = Path(config.checkpoint).name if config.checkpoint else "shipped model"
    return model_predictor(model, config.zoom, resolution), f"{model.arch} ({name})"


def _file_stem(name: str, index: int) -> str:
    """A sample name as a file name: runs of characters other than letters, digits, '.',
    '-' and '_' (the '/' of ``phone/test/000003``) become '_'."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return stem or f"pair_{index:06d}"


def disparity_writer(folder: str) -> Callable:
    """``on_prediction`` of ``evaluate`` writing FOLDER/<sample name>.pfm (``_<index>`` added
    when two names map to the same file)."""
    os.makedirs(folder, exist_ok=True)
    used = set()

    def write(index: int, sample: dict, disparity) -> None:
        stem = _file_stem(sample.get("name", ""), index)
        if stem in used:
            stem = f"{stem}_{index:06d}"
        used.add(stem)
        write_pfm(os.path.join(folder, stem + ".pfm"), disparity)

    return write


def check_outputs(config: EvaluateConfig) -> None:
    """--output and --save-disparity: writable folders, not inside the dataset (--root)."""
    for flag, folder in (("--output", config.output), ("--save-disparity", config.save_disparity)):
        if folder is None:
            continue
        check_writable_output(folder, flag, folder=True)
        if config.root is not None and _within(folder, config.root):
            raise UserError(f"{flag} {folder} is inside --root {config.root}: the dataset is "
                            "an input (a PFM there could replace its ground truth); write "
                            "outside it")


def _within(path: str, root: str) -> bool:
    """Whether ``path`` is ``root`` or lies below it (real paths: links resolved)."""
    path = os.path.abspath(path)
    while True:
        if same_path(path, root):
            return True
        parent = os.path.dirname(path)
        if parent == path:
            return False
        path = parent


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, EvaluateConfig)
    config = dataclass_from_arguments(EvaluateConfig, parser.parse_args(argv))
    resolution = parse_resolution(config.resolution) if config.resolution is not None else None
    if config.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {config.batch_size}")
    if config.num_pairs is not None and config.num_pairs < 1:
        raise UserError(f"--num-pairs must be >= 1, got {config.num_pairs}")
    if config.threads < 0:
        raise UserError(f"--threads must be >= 0 (0: the default), got {config.threads}")
    check_outputs(config)  # before the work: a bad --output must not waste an evaluation
    predict, label = make_predictor(config, resolution)  # first: a bad model path fails fast
    dataset, ground_truth = evaluation_data(config.dataset, config.split, config.root,
                                            config.num_pairs, config.image_size, config.seed)
    if resolution is not None:
        label += f" at {format_resolution(resolution)}"
    if config.zoom != 1.0:
        label += f", r = {config.zoom:g}"
    on_prediction = disparity_writer(config.save_disparity) if config.save_disparity else None
    result = evaluate(predict, dataset, ground_truth, batch_size=config.batch_size,
                      progress=config.progress, on_prediction=on_prediction)
    columns = [key for key in METRIC_ORDER if key in result]
    title = f"{config.dataset} {config.split}, {result['pairs']} pairs"
    table = markdown_table({label: result}, columns)
    print(f"\n{title}\n\n{table}\n")
    if config.output:
        write_resolved_config(config.output, config, ["tools/evaluate.py"] + list(argv))
        with open(os.path.join(config.output, "metrics.md"), "w") as handle:
            handle.write(f"### {title}\n\n{table}\n")
        write_json(os.path.join(config.output, "metrics.json"),
                   {"model": label, "dataset": config.dataset, "split": config.split,
                    "root": config.root, "resolution": config.resolution, "zoom": config.zoom,
                    "metrics": jsonable_metrics(result)})
    return 0


if __name__ == "__main__":
    run_cli(main, sys.argv[1:])
