"""KITTI readers: stereo 2015 (sparse ground truth) and 3D object 2017 (images only).

Layouts (the KITTI stereo 2015 devkit's readme; disparity PNGs as its ``disp_read``)::

    ROOT/training/image_2/000000_10.png   left   (KITTI 2015: frames _10 carry ground truth)
    ROOT/training/image_3/000000_10.png   right
    ROOT/training/disp_occ_0/000000_10.png  uint16 / 256, 0 = invalid   (KITTI 2015 only)

KITTI 3D object 2017 has ``training/image_2`` and ``image_3`` (000000.png ...), no disparity.

``prepare=True`` is the paper's KITTI preparation (Sec. 5.2): every pair is resized to
1280 x 400 (disparity x 1280 / original width); training then takes random 1024 x 384 crops
(``RandomCrop(reader, KITTI_TRAIN_CROP)``), testing uses 1280 x 384.
"""
import glob
import os

from .reader import PairFiles, StereoFiles, require_dir, require_file, resize_stereo
from .sample import DOMAIN_TARGET

KITTI_PREPARED_SIZE = (1280, 400)   # (width, height) after the paper's resize
KITTI_TRAIN_CROP = (384, 1024)      # (height, width) random training crops
KITTI_TEST_SIZE = (1280, 384)       # (width, height) at test time
KITTI_SPLITS = ("training", "testing")


def _kitti_pairs(root, split, pattern, disp_folder):
    if split not in KITTI_SPLITS:
        raise ValueError(f"split must be one of {KITTI_SPLITS}, got {split!r}")
    left_dir = require_dir(os.path.join(os.fspath(root), split, "image_2"), "KITTI left folder")
    right_dir = require_dir(os.path.join(os.fspath(root), split, "image_3"), "KITTI right folder")
    disp_dir = None
    if disp_folder is not None:
        disp_dir = require_dir(os.path.join(os.fspath(root), split, disp_folder),
                               "KITTI disparity folder")
    pairs = []
    for left in sorted(glob.glob(os.path.join(left_dir, pattern))):
        name = os.path.basename(left)
        right = require_file(os.path.join(right_dir, name), "KITTI right view")
        disp = None
        if disp_dir is not None:
            disp = require_file(os.path.join(disp_dir, name), "KITTI disparity")
        pairs.append(PairFiles(os.path.splitext(name)[0], left, right, disp))
    return pairs, os.path.join(left_dir, pattern)


class _KITTIReader(StereoFiles):
    def __init__(self, pairs, description, prepare, domain, hide_ground_truth):
        self.prepare_kitti = bool(prepare)
        super().__init__(pairs, domain, hide_ground_truth, description)

    def prepare(self, left, right, disp, pair):
        if not self.prepare_kitti:
            return left, right, disp
        return resize_stereo(left, right, disp, *KITTI_PREPARED_SIZE)


class KITTI2015(_KITTIReader):
    """KITTI stereo 2015, frames ``*_10`` only; ground truth from ``disp_occ_0`` for the
    ``training`` split (all pixels with a measurement, occluded ones included), none for
    ``testing``. Domain ``"target"`` by default."""

    def __init__(self, root, split: str = "training", prepare: bool = False,
                 domain: str = DOMAIN_TARGET, hide_ground_truth: bool = False):
        disp_folder = "disp_occ_0" if split == "training" else None
        pairs, description = _kitti_pairs(root, split, "*_10.png", disp_folder)
        super().__init__(pairs, description, prepare, domain, hide_ground_truth)


class KITTIObject(_KITTIReader):
    """KITTI 3D object 2017 pairs: images only, ``disp=None``, domain ``"target"`` by default
    (the paper's N_dom = 3000 KITTI training pairs come from here)."""

    def __init__(self, root, split: str = "training", prepare: bool = False,
                 domain: str = DOMAIN_TARGET, hide_ground_truth: bool = False):
        pairs, description = _kitti_pairs(root, split, "*.png", None)
        super().__init__(pairs, description, prepare, domain, hide_ground_truth)
