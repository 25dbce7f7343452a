"""Target domain: smartphone-like stereo pairs whose ground truth never reaches training.

Stands in for the paper's smartphone pairs (Sec. 5.1: 1900 / 320 / 320 pairs at 768 x 768 for
training / validation / testing, no ground truth). The scenes differ from the synthetic
domain on purpose: a back wall, often a floor or table plane receding towards the camera
(disparity growing downwards), and 1..5 large objects with smooth outlines (ellipses, rounded
boxes, smooth blobs) in front; muted "indoor" textures (wood, marble, bricks, dots, fabric,
smooth walls, see ``zole.data.textures``); small disparities as on a phone's dual camera
(default ``max_disparity`` = 0.075 width, 24 px at 320); all seen through a
:class:`~zole.data.phone_camera.PhoneCamera` (noise, photometric mismatch, rectification
error, blur, JPEG).

CPU-sized defaults: 320 x 320 pairs, splits of 400 / 48 / 48 pairs (``PHONE_SPLIT_SIZES``);
pair ``i`` of a split depends only on (seed, split, i) and the size options, and the three
splits draw from disjoint random streams.

Ground truth: ``PhoneStereo`` returns ``disp=None`` always, whatever the split. The hidden
left-view disparity (ideal rectified geometry, NaN where the match x - d leaves the right
image, as in ``zole.data.synthetic``) is available only through :class:`PhoneGroundTruth` /
:func:`phone_ground_truth`, separate objects meant for evaluation code; they re-render the
scene geometry (not its textures), so they never hold images.
"""
import numpy as np
from torch.utils.data import Dataset

from .phone_camera import PhoneCamera
from .render import object_layer, render_stereo
from .sample import DOMAIN_TARGET, make_sample
from .scene import plane_slope, unbounded_plane
from .seeding import derive_rng
from .shapes import blob_mask, ellipse_mask, rounded_rect_mask
from .textures import phone_texture

PHONE_SPLITS = {"train": 0, "val": 1, "test": 2}
PHONE_SPLIT_SIZES = {"train": 400, "val": 48, "test": 48}
PHONE_MAX_DISPARITY_FRACTION = 0.075  # max_disparity = 0.075 width: 24 px at 320, 58 at 768

_FLOOR_PROBABILITY = 0.6
_OBJECT_SCALE = (0.15, 0.4)   # object radius / min(H, W): fewer, larger surfaces
_MAX_SLOPE = 0.08             # gentle slants: phones film fronto-parallel-ish daily scenes


def _smooth_ellipse(rng, size, radius):
    return ellipse_mask(rng, size, radius, min_axis=0.5)


def _smooth_blob(rng, size, radius):
    return blob_mask(rng, size, radius, harmonics=3, wobble=0.25)


_SHAPES = (_smooth_ellipse, rounded_rect_mask, _smooth_blob)


def sample_phone_scene(geometry_rng, height, width, max_disparity):
    """Layers (without textures) of one phone scene."""
    scene_max = max_disparity * geometry_rng.uniform(0.5, 1.0)
    wall_top = 0.25 * scene_max
    wall = unbounded_plane(geometry_rng, height, width, max_disparity,
                                 centre=geometry_rng.uniform(0.2, 0.8) * wall_top, low=0.0,
                                 high=wall_top, max_slope=_MAX_SLOPE)
    layers = [wall]
    if geometry_rng.random() < _FLOOR_PROBABILITY:
        # a floor / table: a plane through the wall at the horizon row, nearer further down;
        # the z-buffer keeps the wall above the horizon and the floor below it
        horizon = geometry_rng.uniform(0.45, 0.8) * height
        at_horizon = float(wall.disparity(width / 2.0, horizon))
        bottom = geometry_rng.uniform(0.5, 0.85) * scene_max
        floor = unbounded_plane(geometry_rng, height, width, max_disparity,
                                            centre=at_horizon, low=0.0, high=scene_max,
                                            max_slope=0.0, cx=width / 2.0, cy=horizon)
        floor.c = max(bottom - at_horizon, 0.0) / max(height - horizon, 1.0)
        layers.append(floor)
    shortest = min(height, width)
    for _ in range(int(geometry_rng.integers(1, 6))):
        radius = max(shortest * geometry_rng.uniform(*_OBJECT_SCALE), 4.0)
        cx = geometry_rng.uniform(0.1, 0.9) * width
        cy = geometry_rng.uniform(0.15, 0.95) * height
        disparity = geometry_rng.uniform(0.35, 1.0) * scene_max
        slope = plane_slope(geometry_rng, disparity, radius, wall_top, scene_max, _MAX_SLOPE)
        raster = 2 * int(np.ceil(radius)) + 3
        shape = _SHAPES[int(geometry_rng.integers(len(_SHAPES)))]
        mask = shape(geometry_rng, raster, radius)
        layers.append(object_layer(cx, cy, radius, geometry_rng.uniform(0, 2 * np.pi),
                                   disparity, slope, mask))
    return layers


class _PhoneScenes:
    """Scene geometry and textures of one split; shared by PhoneStereo and PhoneGroundTruth so
    that both see the same scene for the same (seed, split, index)."""

    def __init__(self, split, num_pairs, height, width, max_disparity, seed):
        if split not in PHONE_SPLITS:
            raise ValueError(f"split must be one of {tuple(PHONE_SPLITS)}, got {split!r}")
        num_pairs = PHONE_SPLIT_SIZES[split] if num_pairs is None else int(num_pairs)
        if num_pairs < 0 or height < 8 or width < 8:
            raise ValueError(f"need num_pairs >= 0 and images >= 8x8, got {num_pairs} pairs "
                             f"of {height}x{width}")
        if max_disparity is None:
            max_disparity = PHONE_MAX_DISPARITY_FRACTION * width
        if not max_disparity > 0:
            raise ValueError(f"max_disparity must be > 0, got {max_disparity}")
        self.split, self.num_pairs, self.seed = split, num_pairs, seed
        self.height, self.width, self.max_disparity = int(height), int(width), float(max_disparity)

    def keys(self, index):
        if not 0 <= index < self.num_pairs:
            raise IndexError(f"index {index} out of range for {self.num_pairs} {self.split} pairs")
        return (self.seed, PHONE_SPLITS[self.split], index)

    def render(self, index, with_colour):
        keys = self.keys(index)
        layers = sample_phone_scene(derive_rng("phone-geometry", *keys),
                                           self.height, self.width, self.max_disparity)

        def texture(k, rows, cols):
            return phone_texture(derive_rng("phone-texture", *keys, k), rows, cols)

        return render_stereo(layers, self.height, self.width, texture_fn=texture,
                             with_colour=with_colour)


class PhoneStereo(Dataset):
    """Smartphone-like pairs, domain ``"target"``, ``disp`` always None.

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        num_pairs: length; default ``PHONE_SPLIT_SIZES[split]`` (400 / 48 / 48).
        height, width: image size (default 320 x 320).
        max_disparity: largest disparity of a scene, px (default 0.075 width).
        camera: the :class:`PhoneCamera` (default degradations; ``PhoneCamera.clean()`` = none).
        seed: user seed.
    """

    def __init__(self, split: str = "train", num_pairs: int = None, height: int = 320,
                 width: int = 320, max_disparity: float = None, camera: PhoneCamera = None,
                 seed: int = 0):
        self._scenes = _PhoneScenes(split, num_pairs, height, width, max_disparity, seed)
        self.camera = PhoneCamera() if camera is None else camera
        if not isinstance(self.camera, PhoneCamera):
            raise ValueError(f"camera must be a PhoneCamera, got {type(self.camera).__name__}")

    @property
    def split(self) -> str:
        return self._scenes.split

    def __len__(self):
        return self._scenes.num_pairs

    def __getitem__(self, index: int) -> dict:
        pair = self._scenes.render(index, with_colour=True)
        camera_rng = derive_rng("phone-camera", *self._scenes.keys(index))
        left, right = self.camera.apply(pair.left, pair.right, camera_rng)
        return make_sample(left, right, None, f"phone/{self.split}/{index:06d}", DOMAIN_TARGET)


class PhoneGroundTruth:
    """Hidden ground truth of a :class:`PhoneStereo` split, for evaluation only.

    ``PhoneGroundTruth(split, ...)[i]`` is the float32 H x W positive left-view disparity of
    ``PhoneStereo(split, ...)[i]`` with the same size options and seed (the camera does not
    change it), NaN where the match leaves the right image. Not a torch Dataset on purpose: it
    is not meant to be wrapped into a training loader.
    """

    def __init__(self, split: str = "test", num_pairs: int = None, height: int = 320,
                 width: int = 320, max_disparity: float = None, seed: int = 0):
        self._scenes = _PhoneScenes(split, num_pairs, height, width, max_disparity, seed)

    @classmethod
    def for_dataset(cls, dataset: PhoneStereo) -> "PhoneGroundTruth":
        scenes = dataset._scenes
        return cls(scenes.split, scenes.num_pairs, scenes.height, scenes.width,
                   scenes.max_disparity, scenes.seed)

    def __len__(self):
        return self._scenes.num_pairs

    def __getitem__(self, index: int) -> np.ndarray:
        pair = self._scenes.render(index, with_colour=False)
        disp = pair.disp.copy()
        disp[pair.out_of_frame] = np.nan
        return disp


def phone_ground_truth(split: str, index: int, **options) -> np.ndarray:
    """``PhoneGroundTruth(split, **options)[index]``."""
    return PhoneGroundTruth(split, **options)[index]
