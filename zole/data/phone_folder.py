"""``PhoneFolder``: a folder of real phone pairs (or any rectified pairs).

Two layouts, tried in this order::

    ROOT/left/NAME.ext   ROOT/right/NAME.ext         (matching stems)
    ROOT/NAME_L.ext      ROOT/NAME_R.ext

with any image format OpenCV reads, and optionally ``ROOT/disp/NAME.{pfm,png,npy}``
(PFM, KITTI-style 16-bit PNG or .npy; same stem as the left view) for pairs that have ground
truth; pairs without a disparity file get ``disp=None``.
"""
import glob
import os

from .reader import PairFiles, StereoFiles
from .sample import DOMAIN_TARGET

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm",
                    ".pgm", ".pnm", ".jp2")
DISPARITY_EXTENSIONS = (".pfm", ".png", ".npy")


def _images_by_stem(folder):
    images = {}
    for path in sorted(glob.glob(os.path.join(folder, "*"))):
        stem, extension = os.path.splitext(os.path.basename(path))
        if extension.lower() in IMAGE_EXTENSIONS and os.path.isfile(path):
            if stem in images:
                raise ValueError(f"two images with stem {stem!r} in {folder}: "
                                 f"{images[stem]} and {path}")
            images[stem] = path
    return images


def _suffixed(root, suffix):
    images = {}
    for stem, path in _images_by_stem(root).items():
        if stem.endswith(suffix):
            images[stem[:-len(suffix)]] = path
    return images


class PhoneFolder(StereoFiles):
    """Pairs of a phone folder (module docstring); domain ``"target"`` by default."""

    def __init__(self, root, domain: str = DOMAIN_TARGET, hide_ground_truth: bool = False):
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise FileNotFoundError(f"phone folder not found: {root}")
        if os.path.isdir(os.path.join(root, "left")) and os.path.isdir(os.path.join(root, "right")):
            lefts = _images_by_stem(os.path.join(root, "left"))
            rights = _images_by_stem(os.path.join(root, "right"))
            layout = f"{root}/left/* with {root}/right/*"
        else:
            lefts, rights = _suffixed(root, "_L"), _suffixed(root, "_R")
            layout = f"{root}/NAME_L.* with {root}/NAME_R.*"
        unmatched = sorted(set(lefts) ^ set(rights))
        if unmatched:
            raise ValueError(f"{layout}: views without a partner: {', '.join(unmatched[:5])}"
                             + (" ..." if len(unmatched) > 5 else ""))
        disp_dir = os.path.join(root, "disp")
        pairs = []
        for name in sorted(lefts):
            disp = None
            if os.path.isdir(disp_dir):
                found = [os.path.join(disp_dir, name + ext) for ext in DISPARITY_EXTENSIONS
                         if os.path.isfile(os.path.join(disp_dir, name + ext))]
                if len(found) > 1:
                    raise ValueError(f"several disparity files for {name}: {', '.join(found)}")
                disp = found[0] if found else None
            pairs.append(PairFiles(name, lefts[name], rights[name], disp))
        super().__init__(pairs, domain, hide_ground_truth, layout)
