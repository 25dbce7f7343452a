"""Scale diversity (the paper's Section 3.2, Table 3 and Fig. 3): one model, many input scales.

Feeding the same pair at a finer scale gives another disparity map (eq. 1 with r = zoom):

    D' = (1 / r) down_r( S( up_r(P) ) )

and a pair resized to an input resolution W' x H' (Table 3: "a resolution of N means the
stereo pairs are resized to N x N") gives (W / W') resize_back(S(resize(P))): both
``zole.zoom.rescaled`` of any predictor (a network, an ONNX model, a classical matcher). The
3-px error first falls then rises with the scale (DispNetC on KITTI 2015: 14.26% at 896,
8.81% at 1664, 10.53% at 2432). ``scale_diversity`` measures that curve for a model on any
dataset with ground truth; ``save_zoom_strip`` draws the disparity of one pair at r = 1, 1.5, 2
(Fig. 3).

Scales are written ``WxH`` (``1280x384``) or ``N`` (N x N) for input resolutions, and as
numbers for zoom ratios. Internally a resolution is (H, W), as everywhere in zole.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from zole.checkpoint import load_checkpoint
from zole.cli import write_resolved_config
from zole.config import ComputeOptions
from zole.data import InMemoryCache, collate_stereo
from zole.data.factory import KINDS, evaluation_data
from zole.devices import resolve_device
from zole.evaluation import evaluate, model_predictor
from zole.report import markdown_table, save_comparison_strip, write_json
from zole.zoom import check_zoom

__all__ = ["DEFAULT_ZOOMS", "STRIP_ZOOMS", "Scale", "ScaleDiversityConfig", "parse_resolution",
           "format_resolution", "scales_of", "scale_diversity", "save_zoom_strip",
           "jsonable_metrics", "run_scale_diversity"]

# Zoom ratios swept when neither --zooms nor --resolutions is given: the paper's r = 1, 1.5, 2
# of Fig. 3 and the 1.2 .. 2 range it found to work for ZOLE.
DEFAULT_ZOOMS = (1.0, 1.25, 1.5, 2.0)
# The disparity strip of Fig. 3.
STRIP_ZOOMS = (1.0, 1.5, 2.0)
TABLE_COLUMNS = ("3px", "epe", "d1", "psnr", "ssim")

_RESOLUTION = re.compile(r"^\s*(\d+)\s*(?:[xX]\s*(\d+))?\s*$")


def parse_resolution(text: str) -> Tuple[int, int]:
    """``"WxH"`` (e.g. ``"1280x384"``) or ``"N"`` (N x N) -> (H, W); ValueError otherwise."""
    match = _RESOLUTION.match(str(text))
    if match is None:
        raise ValueError(f"resolution {text!r} is not WxH (e.g. 1024x1024 or 1280x384) or N")
    width = int(match.group(1))
    height = int(match.group(2)) if match.group(2) is not None else width
    if width < 1 or height < 1:
        raise ValueError(f"resolution {text!r} must be positive")
    return height, width


def format_resolution(resolution: Tuple[int, int]) -> str:
    """(H, W) -> ``"WxH"``."""
    return f"{resolution[1]}x{resolution[0]}"


@dataclass(frozen=True)
class Scale:
    """One input scale: a zoom ratio r and/or an input resolution (H, W)."""

    zoom: float = 1.0
    resolution: Optional[Tuple[int, int]] = None

    @property
    def label(self) -> str:
        parts = [] if self.resolution is None else [format_resolution(self.resolution)]
        if self.zoom != 1.0 or self.resolution is None:
            parts.append(f"r = {self.zoom:g}")
        return ", ".join(parts)


def scales_of(resolutions: Sequence[str] = (), zooms: Sequence[float] = ()) -> List[Scale]:
    """The scales of a sweep: each resolution (at r = 1), then each zoom (at the data's own
    size); ``DEFAULT_ZOOMS`` when both are empty."""
    if not resolutions and not zooms:
        zooms = DEFAULT_ZOOMS
    scales = [Scale(resolution=parse_resolution(text)) for text in resolutions]
    scales += [Scale(zoom=check_zoom(zoom)) for zoom in zooms]
    return scales


class _Cached:
    """The ground truth of a dataset kept in memory (each scale reads it once more)."""

    def __init__(self, ground_truth):
        self.ground_truth, self._maps = ground_truth, {}

    def __len__(self):
        return len(self.ground_truth)

    def __getitem__(self, index):
        if index not in self._maps:
            self._maps[index] = self.ground_truth[index]
        return self._maps[index]


def scale_diversity(predictor_at: Callable[[Scale], Callable], scales: Sequence[Scale], dataset,
                    ground_truth=None, batch_size: int = 4,
                    progress: bool = False) -> Dict[str, Dict[str, float]]:
    """``{scale label: evaluate(...)}`` (3px, epe, d1, psnr, ssim, pairs) for each scale.

    ``predictor_at(scale)`` returns the batch predictor at that scale (for a network:
    ``lambda s: model_predictor(model, s.zoom, s.resolution)``). The dataset and ground truth
    are kept in memory across scales. ValueError when no pair has ground truth.
    """
    if not scales:
        raise ValueError("scale_diversity needs at least one scale")
    dataset = InMemoryCache(dataset)
    ground_truth = None if ground_truth is None else _Cached(ground_truth)
    rows = {}
    for scale in scales:
        result = evaluate(predictor_at(scale), dataset, ground_truth, batch_size=batch_size,
                          progress=progress)
        if "3px" not in result:
            raise ValueError("scale diversity needs ground truth; no pair of the dataset has any")
        rows[scale.label] = result
    return rows


def save_zoom_strip(predict_at_zoom: Callable[[float], Callable], sample: dict, path: str,
                    zooms: Sequence[float] = STRIP_ZOOMS,
                    ground_truth=None) -> Dict[str, np.ndarray]:
    """The paper's Fig. 3 for one pair: left image, then the disparity at each zoom ratio
    (same colour scale), then the ground truth if given. Returns the maps by column name."""
    batch = collate_stereo([sample])
    columns = {}
    for zoom in zooms:
        disparity = predict_at_zoom(check_zoom(zoom))(batch["left"], batch["right"])
        columns[f"r = {zoom:g}"] = disparity[0, 0].cpu().numpy()
    if ground_truth is not None:
        columns["ground truth"] = np.asarray(ground_truth, dtype=np.float32)
    save_comparison_strip([sample["left"]], {name: [value] for name, value in columns.items()},
                          path)
    return columns


def jsonable_metrics(result: Dict[str, float]) -> Dict[str, Optional[float]]:
    """NaN (metric undefined) -> None, so the JSON is standard."""
    return {key: (None if isinstance(value, float) and math.isnan(value) else value)
            for key, value in result.items()}


@dataclass
class ScaleDiversityConfig(ComputeOptions):
    """Settings of ``tools/scale_diversity.py`` (flags are derived from these fields)."""

    checkpoint: Optional[str] = field(default=None, metadata={"help": "model checkpoint (.pt, .caffemodel, .caffemodel.h5, .onnx weights; default: the shipped zole_dispnetc.pt)"})
    resolutions: Tuple[str, ...] = field(default=(), metadata={"help": "input resolutions WxH or N (N x N), e.g. 896x256 1280x384"})
    zooms: Tuple[float, ...] = field(default=(), metadata={"help": f"zoom ratios r (eq. 1); with neither this nor --resolutions: {' '.join(f'{z:g}' for z in DEFAULT_ZOOMS)}"})
    dataset: str = field(default="phone", metadata={"help": "dataset with ground truth", "choices": KINDS})
    root: Optional[str] = field(default=None, metadata={"help": "root of --dataset (real datasets)"})
    split: str = field(default="test", metadata={"help": "train, val or test", "choices": ("train", "val", "test")})
    num_pairs: Optional[int] = field(default=None, metadata={"help": "pairs to evaluate (default: all of the split)"})
    image_size: Tuple[int, int] = field(default=(320, 320), metadata={"help": "H W of the embedded data"})
    seed: int = field(default=0, metadata={"help": "seed of the embedded data"})
    pair_index: int = field(default=0, metadata={"help": "pair of the disparity strip"})
    strip_zooms: Tuple[float, ...] = field(default=STRIP_ZOOMS, metadata={"help": "zoom ratios of the strip (the paper's Fig. 3)"})
    batch_size: int = field(default=4, metadata={"help": "pairs per forward pass"})
    output: str = field(default="runs/scale_diversity", metadata={"help": "output folder"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def run_scale_diversity(config: ScaleDiversityConfig, argv: Optional[List[str]] = None) -> Dict:
    """Sweep, print and write ``scale_diversity.md``, ``scale_diversity.json``, the strip
    ``scale_diversity.png`` and the resolved config into ``config.output``."""
    scales = scales_of(config.resolutions, config.zooms)
    if config.dataset == "kitti-object":
        raise ValueError("kitti-object has no ground truth; scale diversity needs it")
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    dataset, ground_truth = evaluation_data(config.dataset, config.split, config.root,
                                            config.num_pairs, config.image_size, config.seed)
    if not 0 <= config.pair_index < len(dataset):
        raise ValueError(f"--pair-index {config.pair_index} is outside the {len(dataset)} pairs")
    model = load_checkpoint(config.checkpoint, map_location=device)
    os.makedirs(config.output, exist_ok=True)
    write_resolved_config(config.output, config, argv)

    rows = scale_diversity(lambda scale: model_predictor(model, scale.zoom, scale.resolution),
                           scales, dataset, ground_truth, config.batch_size, config.progress)
    table = markdown_table(rows, TABLE_COLUMNS, first="input scale")
    title = (f"Scale diversity: {config.checkpoint or 'shipped model'} on {config.dataset} "
             f"{config.split}, {len(dataset)} pairs")
    print(f"\n{title}\n\n{table}\n")
    with open(os.path.join(config.output, "scale_diversity.md"), "w") as handle:
        handle.write(f"### {title}\n\n{table}\n")
    write_json(os.path.join(config.output, "scale_diversity.json"),
               {"checkpoint": config.checkpoint, "dataset": config.dataset, "split": config.split,
                "pairs": len(dataset),
                "scales": [{"label": scale.label, "zoom": scale.zoom,
                            "resolution": None if scale.resolution is None
                            else format_resolution(scale.resolution),
                            "metrics": jsonable_metrics(rows[scale.label])} for scale in scales]})
    sample = dataset[config.pair_index]
    truth = ground_truth[config.pair_index] if ground_truth is not None else sample["disp"]
    save_zoom_strip(lambda zoom: model_predictor(model, zoom), sample,
                    os.path.join(config.output, "scale_diversity.png"), config.strip_zooms, truth)
    return rows
