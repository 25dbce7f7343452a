"""Synthetic source domain: procedural "flying things" stereo pairs with exact ground truth.

Stands in for FlyingThings3D. Each pair is a textured, slightly slanted background plane far
away and 5..20 textured objects (polygons, ellipses, smooth blobs) flying in front of it, each
a slanted plane d(x, y) = a + b (x - cx) + c (y - cy) at a random depth, rendered into both
views with a z-buffer (larger disparity = nearer wins) by ``zole.data.render``: the right view
is exact at sub-pixel disparity (each object's texture and outline are sampled in its own
coordinates at x_left = x_right + d).

Depth distribution: every scene draws its own depth scale, a largest disparity uniform in
0.25..1 of ``max_disparity`` (cameras at different distances from the action, as in
FlyingThings3D); the background lies in 0..0.1 of that and objects in 0.1..1 of it, uniform
in disparity. The FlyingThings3D-80 filter below keeps about 40% of the scenes (measured: 45%
of 200 at 96 px width), near FlyingThings3D-80's 9619 of 26760 pairs (36%).

Ground-truth rule (``disp``): like FlyingThings3D, every pixel has a disparity, occluded ones
included; the only NaN pixels are those whose match x - d falls left of the right image
(x - d < 0), which no image evidence can support. ``nan_occluded=True`` also sets NaN where
the surface point is hidden in the right view by a nearer surface.

Defaults are CPU-sized: 320 x 320 pairs, ``max_disparity`` = width / 5 (64 px at 320, 192 px
at FlyingThings3D's 960 px width: a little beyond the 160 px that DispNetC's correlation
reaches, 40 displacements at 1/4 resolution, so the nearest objects are hard, as there).
"""
import numpy as np
from torch.utils.data import Dataset

from .render import object_layer, render_stereo, render_view, out_of_frame, to_uint8
from .sample import DOMAIN_SYNTHETIC, make_sample
from .scene import plane_slope, unbounded_plane
from .seeding import derive_rng
from .shapes import blob_mask, ellipse_mask, polygon_mask
from .textures import synthetic_texture

SYNTHETIC_SPLITS = {"train": 0, "test": 1}
DEFAULT_MAX_DISPARITY_FRACTION = 0.2  # max_disparity = width / 5

# FlyingThings3D-80 (the paper, Sec. 5.1): keep pairs whose max disparity is <= 80 px at
# 768 px width (after resizing 960 -> 768). The analogue at another width scales with it.
FT3D80_MAX_DISPARITY = 80.0
FT3D80_WIDTH = 768


def flyingthings3d_80_threshold(width: int) -> float:
    """The FlyingThings3D-80 threshold scaled to ``width``: 80 * width / 768 px."""
    return FT3D80_MAX_DISPARITY * width / FT3D80_WIDTH


_SHAPES = (polygon_mask, ellipse_mask, blob_mask)
_OBJECT_SCALE = (0.04, 0.3)    # object radius / min(H, W), log-uniform
_BACKGROUND_SPAN = 0.1         # background disparity within 0..0.1 of the scene's largest
_MAX_SLOPE = 0.25              # |grad d| in px per px: strongly slanted yet |b| << 1


def sample_synthetic_scene(geometry_rng, height, width, max_disparity, num_objects):
    """Layers (without textures) of one scene."""
    scene_max = max_disparity * geometry_rng.uniform(0.25, 1.0)
    background_top = _BACKGROUND_SPAN * scene_max
    background = unbounded_plane(
        geometry_rng, height, width, max_disparity,
        centre=geometry_rng.uniform(0.1, 0.9) * background_top,
        low=0.0, high=background_top, max_slope=_MAX_SLOPE)
    layers = [background]
    count = int(geometry_rng.integers(num_objects[0], num_objects[1] + 1))
    shortest = min(height, width)
    for _ in range(count):
        radius = max(shortest * float(np.exp(geometry_rng.uniform(*np.log(_OBJECT_SCALE)))), 3.0)
        cx = geometry_rng.uniform(-0.1, 1.1) * width
        cy = geometry_rng.uniform(-0.1, 1.1) * height
        disparity = geometry_rng.uniform(background_top, scene_max)
        slope = (0.0, 0.0)
        if geometry_rng.random() < 0.8:
            slope = plane_slope(geometry_rng, disparity, radius, background_top, scene_max,
                                _MAX_SLOPE)
        raster = 2 * int(np.ceil(radius)) + 3
        shape = _SHAPES[int(geometry_rng.integers(len(_SHAPES)))]
        mask = shape(geometry_rng, raster, radius)
        layers.append(object_layer(cx, cy, radius, geometry_rng.uniform(0, 2 * np.pi),
                                   disparity, slope, mask))
    return layers


class SyntheticStereo(Dataset):
    """Procedural synthetic stereo pairs, domain ``"synthetic"``, with ground truth.

    Args:
        num_pairs: dataset length.
        height, width: image size (default 320 x 320).
        max_disparity: largest disparity a scene can have, px (default width / 5).
        seed: user seed; pair ``i`` depends only on (seed, split, i) (and the size options).
        split: ``"train"`` or ``"test"`` (disjoint random streams).
        num_objects: (min, max) number of flying objects per scene (default 5..20).
        max_disparity_filter: None, a threshold in px, or ``"ft3d80"`` for
            :func:`flyingthings3d_80_threshold` (width). Pair i is then the first of the
            candidate scenes (seed, split, i, attempt = 0, 1, ...) whose largest disparity over
            pixels whose match stays in the frame is <= threshold: deterministic and
            independent of other indices.
        nan_occluded: also mark pixels occluded in the right view NaN (default False: the
            FlyingThings3D convention, see the module docstring).
        max_attempts: candidates tried per index before giving up with ValueError.
    """

    def __init__(self, num_pairs: int, height: int = 320, width: int = 320,
                 max_disparity: float = None, seed: int = 0, split: str = "train",
                 num_objects=(5, 20), max_disparity_filter=None, nan_occluded: bool = False,
                 max_attempts: int = 200):
        if split not in SYNTHETIC_SPLITS:
            raise ValueError(f"split must be one of {tuple(SYNTHETIC_SPLITS)}, got {split!r}")
        if num_pairs < 0 or height < 8 or width < 8:
            raise ValueError(f"need num_pairs >= 0 and images >= 8x8, got {num_pairs} pairs "
                             f"of {height}x{width}")
        if not 0 <= num_objects[0] <= num_objects[1]:
            raise ValueError(f"num_objects must be (min, max) with 0 <= min <= max, "
                             f"got {num_objects}")
        if max_disparity is None:
            max_disparity = DEFAULT_MAX_DISPARITY_FRACTION * width
        if not max_disparity > 0:
            raise ValueError(f"max_disparity must be > 0, got {max_disparity}")
        if max_disparity_filter == "ft3d80":
            max_disparity_filter = flyingthings3d_80_threshold(width)
        if max_disparity_filter is not None and not max_disparity_filter > 0:
            raise ValueError(f"max_disparity_filter must be > 0 px, None or 'ft3d80', "
                             f"got {max_disparity_filter!r}")
        self.num_pairs = int(num_pairs)
        self.height, self.width = int(height), int(width)
        self.max_disparity = float(max_disparity)
        self.seed = seed
        self.split = split
        self.num_objects = (int(num_objects[0]), int(num_objects[1]))
        self.max_disparity_filter = max_disparity_filter
        self.nan_occluded = nan_occluded
        self.max_attempts = max_attempts

    def __len__(self):
        return self.num_pairs

    def _keys(self, index, attempt):
        return (self.seed, SYNTHETIC_SPLITS[self.split], index, attempt)

    def scene(self, index: int):
        """(attempt, layers without textures) of pair ``index``."""
        if not 0 <= index < self.num_pairs:
            raise IndexError(f"index {index} out of range for {self.num_pairs} pairs")
        for attempt in range(self.max_attempts):
            rng = derive_rng("synthetic-geometry", *self._keys(index, attempt))
            layers = sample_synthetic_scene(rng, self.height, self.width,
                                                   self.max_disparity, self.num_objects)
            if self.max_disparity_filter is None:
                return attempt, layers
            disp = render_view(layers, self.height, self.width, "left", with_colour=False)[1]
            if disp[~out_of_frame(disp)].max() <= self.max_disparity_filter:
                return attempt, layers
        raise ValueError(f"no scene with max disparity <= {self.max_disparity_filter} px in "
                         f"{self.max_attempts} attempts for index {index} (max_disparity "
                         f"{self.max_disparity}); raise the filter or lower max_disparity")

    def render(self, index: int, with_occlusion: bool = False):
        """The full :class:`zole.data.render.StereoRender` of pair ``index`` (float colour)."""
        attempt, layers = self.scene(index)

        def texture(k, rows, cols):
            rng = derive_rng("synthetic-texture", *self._keys(index, attempt), k)
            return synthetic_texture(rng, rows, cols)

        return render_stereo(layers, self.height, self.width, texture_fn=texture,
                             with_occlusion=with_occlusion)

    def __getitem__(self, index: int) -> dict:
        pair = self.render(index, with_occlusion=self.nan_occluded)
        disp = pair.disp.copy()
        disp[pair.out_of_frame] = np.nan
        if self.nan_occluded:
            disp[pair.occluded] = np.nan
        return make_sample(to_uint8(pair.left), to_uint8(pair.right), disp,
                           f"synthetic/{self.split}/{index:06d}", DOMAIN_SYNTHETIC)
