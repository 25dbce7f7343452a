"""``Middlebury``: one folder per scene (Middlebury 2014 / 2021 layout)::

    ROOT/SCENE/im0.png   left      ROOT/SCENE/im1.png   right
    ROOT/SCENE/disp0GT.pfm or ROOT/SCENE/disp0.pfm   left disparity, inf = unknown -> NaN

Scenes without a disparity file (test scenes) get ``disp=None``.
"""
import os

from .reader import PairFiles, StereoFiles, require_dir
from .sample import DOMAIN_TARGET

MIDDLEBURY_DISPARITY_NAMES = ("disp0GT.pfm", "disp0.pfm")  # preference order


class Middlebury(StereoFiles):
    """Middlebury scenes under ``root``; domain ``"target"`` by default."""

    def __init__(self, root, domain: str = DOMAIN_TARGET, hide_ground_truth: bool = False):
        root = require_dir(os.fspath(root), "Middlebury folder")
        pairs = []
        for scene in sorted(os.listdir(root)):
            folder = os.path.join(root, scene)
            left, right = os.path.join(folder, "im0.png"), os.path.join(folder, "im1.png")
            if not (os.path.isfile(left) and os.path.isfile(right)):
                continue
            disp = next((os.path.join(folder, name) for name in MIDDLEBURY_DISPARITY_NAMES
                         if os.path.isfile(os.path.join(folder, name))), None)
            pairs.append(PairFiles(scene, left, right, disp))
        super().__init__(pairs, domain, hide_ground_truth, f"{root}/*/im0.png with im1.png")
