"""FlyingThings3D reader (with the paper's FlyingThings3D-80 preparation) and writer.

Layout (the FlyingThings3D release of Mayer et al., CVPR 2016; disparities in PFM)::

    ROOT/frames_cleanpass/TRAIN/A/0000/left/0006.png     (and right/0006.png)
    ROOT/frames_finalpass/...                              (same names, rendered with blur)
    ROOT/disparity/TRAIN/A/0000/left/0006.pfm

splits TRAIN / TEST, subsets A, B, C, sequences of 10 frames numbered 0006..0015, 960 x 540.
The disparity PFMs of the release hold POSITIVE values for the left view (x_right = x_left - d),
the convention of zole, so they are used as stored (the released DispNetC negates them
internally: it trains on negated disparity and predicts negative values, see the NegReLU and
``disp_gt_neg`` layers of prototxt_ref/DispNetC_train.prototxt). Every pixel has a disparity;
only the left view's disparity is read.

FlyingThings3D-80 (paper Sec. 5.1), ``prepare_80=True``: pairs resized by 0.8 (960 x 540 ->
768 x 432; area averaging for images, nearest neighbour for disparity), disparity values x0.8,
and only pairs whose largest disparity after that is <= 80 px are kept ("9619 available
examples"). Finding them reads every disparity file once at construction; pass ``cache_path``
to store the per-pair maxima in a JSON file and reuse them.
"""
import glob
import json
import os

import numpy as np

from ..io import read_disparity, write_image, write_pfm
from .reader import PairFiles, StereoFiles, require_dir, require_file, resize_stereo
from .sample import DOMAIN_SYNTHETIC
from .synthetic import FT3D80_MAX_DISPARITY

FT3D_PASSES = ("frames_cleanpass", "frames_finalpass")
FT3D_SPLITS = ("TRAIN", "TEST")
FT3D_SUBSETS = ("A", "B", "C")
FT3D_FIRST_FRAME = 6      # frames are numbered 0006..0015 in every sequence
FT3D_FRAMES = 10
FT3D80_SCALE = 0.8        # 960 -> 768 px width, 540 -> 432 px height


def _check_choice(value, choices, what):
    if value not in choices:
        raise ValueError(f"{what} must be one of {choices}, got {value!r}")
    return value


def _prepared_size(width, height):
    return int(round(width * FT3D80_SCALE)), int(round(height * FT3D80_SCALE))


class FlyingThings3D(StereoFiles):
    """FlyingThings3D pairs under ``root``; domain ``"synthetic"`` by default.

    Args:
        root: folder holding ``frames_cleanpass`` / ``frames_finalpass`` and ``disparity``.
        split: ``"TRAIN"`` or ``"TEST"``.
        pass_: ``"frames_cleanpass"`` or ``"frames_finalpass"``.
        prepare_80: FlyingThings3D-80 preparation and filter (module docstring).
        domain, hide_ground_truth: see ``zole.data.reader``.
        cache_path: JSON file caching per-pair max disparity for ``prepare_80``.
    """

    def __init__(self, root, split: str = "TRAIN", pass_: str = "frames_cleanpass",
                 prepare_80: bool = False, domain: str = DOMAIN_SYNTHETIC,
                 hide_ground_truth: bool = False, cache_path=None):
        root = os.fspath(root)
        _check_choice(split, FT3D_SPLITS, "split")
        _check_choice(pass_, FT3D_PASSES, "pass_")
        frames = require_dir(os.path.join(root, pass_, split), "FlyingThings3D frames folder")
        pairs = []
        for left in sorted(glob.glob(os.path.join(frames, "*", "*", "left", "*.png"))):
            sequence_dir = os.path.dirname(os.path.dirname(left))
            subset, sequence = os.path.split(os.path.relpath(sequence_dir, frames))
            frame = os.path.splitext(os.path.basename(left))[0]
            right = os.path.join(sequence_dir, "right", os.path.basename(left))
            disp = os.path.join(root, "disparity", split, subset, sequence, "left", frame + ".pfm")
            pairs.append(PairFiles(f"{split}/{subset}/{sequence}/{frame}", left,
                                   require_file(right, "FlyingThings3D right view"),
                                   require_file(disp, "FlyingThings3D disparity")))
        self.prepare_80 = bool(prepare_80)
        if self.prepare_80:
            maxima = self._max_disparities(pairs, cache_path)
            pairs = [pair for pair in pairs if maxima[pair.name] <= FT3D80_MAX_DISPARITY]
        super().__init__(pairs, domain, hide_ground_truth,
                         f"{frames}/*/*/left/*.png" + (" with max disparity <= 80 px after x0.8"
                                                      if self.prepare_80 else ""))

    @staticmethod
    def _max_disparities(pairs, cache_path):
        """Largest finite disparity of each pair after the x0.8 preparation, {name: px}."""
        cached = {}
        if cache_path is not None and os.path.isfile(cache_path):
            with open(cache_path) as handle:
                cached = json.load(handle)
        maxima = {}
        for pair in pairs:
            if pair.name in cached:
                maxima[pair.name] = float(cached[pair.name])
                continue
            disp = read_disparity(pair.disp)
            width, height = _prepared_size(disp.shape[1], disp.shape[0])
            dummy = np.zeros(disp.shape + (3,), dtype=np.uint8)
            disp = resize_stereo(dummy, dummy, disp, width, height)[2]
            finite = disp[np.isfinite(disp)]
            maxima[pair.name] = float(finite.max()) if finite.size else 0.0
        if cache_path is not None and maxima.keys() - cached.keys():
            temporary = f"{cache_path}.tmp"
            with open(temporary, "w") as handle:
                json.dump({**cached, **maxima}, handle, indent=0, sort_keys=True)
            os.replace(temporary, cache_path)
        return maxima

    def prepare(self, left, right, disp, pair):
        if not self.prepare_80:
            return left, right, disp
        width, height = _prepared_size(left.shape[1], left.shape[0])
        return resize_stereo(left, right, disp, width, height)


def export_flyingthings3d(dataset, root, pass_: str = "frames_cleanpass",
                          split: str = "TRAIN") -> list:
    """Write every sample of ``dataset`` (which must have ground truth) in the FlyingThings3D
    layout under ``root``: PNG views, left-view disparity as little-endian PFM (NaN kept).

    Sample i becomes frame 0006 + i % 10 of sequence i // 10 of subset A (then B, C after
    10000 sequences). Returns the names ``"TRAIN/A/0000/0006"``, ... that
    :class:`FlyingThings3D` gives the pairs when it reads them back.
    """
    root = os.fspath(root)
    _check_choice(split, FT3D_SPLITS, "split")
    _check_choice(pass_, FT3D_PASSES, "pass_")
    sequences_per_subset = 10000
    if len(dataset) > FT3D_FRAMES * sequences_per_subset * len(FT3D_SUBSETS):
        raise ValueError(f"cannot export {len(dataset)} pairs in the FlyingThings3D layout")
    names = []
    for index in range(len(dataset)):
        sample = dataset[index]
        if sample["disp"] is None:
            raise ValueError(f"{sample['name']}: export_flyingthings3d needs ground truth")
        sequence_index, frame_index = divmod(index, FT3D_FRAMES)
        subset = FT3D_SUBSETS[sequence_index // sequences_per_subset]
        sequence = f"{sequence_index % sequences_per_subset:04d}"
        frame = f"{FT3D_FIRST_FRAME + frame_index:04d}"
        frames_dir = os.path.join(root, pass_, split, subset, sequence)
        disp_dir = os.path.join(root, "disparity", split, subset, sequence, "left")
        for view in ("left", "right"):
            os.makedirs(os.path.join(frames_dir, view), exist_ok=True)
            write_image(os.path.join(frames_dir, view, frame + ".png"), sample[view])
        os.makedirs(disp_dir, exist_ok=True)
        write_pfm(os.path.join(disp_dir, frame + ".pfm"), sample["disp"])
        names.append(f"{split}/{subset}/{sequence}/{frame}")
    return names
