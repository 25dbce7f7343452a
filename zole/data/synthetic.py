"""Synthetic source domain: procedural "flying things" stereo pairs with exact ground truth.

Stands in for FlyingThings3D (Mayer et al., CVPR 2016): every scene is a background surface
and many textured objects flying in front of it at independent random depths, rendered into
both views with a z-buffer (larger disparity = nearer wins) by ``zole.data.render``; the right
view is exact at sub-pixel disparity. What FlyingThings3D has, and so this domain:

- many objects per scene (25..45 at 320 x 320, so that objects, not the background, cover
  about three quarters of the image), at independent depths, occluding each other;
- slanted planes and curved patches (domes, bowls, saddles, cylinders: quadratic disparity);
- thin structures (rods, cables, bent twigs 1.5..5 px wide) and small objects (radius 1.5..5%
  of the image) beside large ones (up to 45%);
- a background that is not pinned near zero disparity: it lies anywhere in 0..0.5 of the
  scene's largest disparity;
- disparities spread over the whole range DispNetC handles at the training size: the default
  ``max_disparity`` is a quarter of the width (80 px at 320; DispNetC's correlation reaches
  160 px, 40 displacements at 1/4 resolution). Each scene draws its own depth scale, a largest
  disparity uniform in 0.2..1 of ``max_disparity`` (cameras at different distances from the
  action), so that no narrow band holds most pixels (``tools/domain_stats.py`` prints the
  histogram);
- textures from a rich bank at many scales and contrasts (``zole.data.textures``).

The FlyingThings3D-80 filter below keeps about a third of the scenes, near FlyingThings3D-80's
9619 of 26760 pairs (36%).

Ground-truth rule (``disp``): like FlyingThings3D, every pixel has a disparity, occluded ones
included; the only NaN pixels are those whose match x - d falls left of the right image
(x - d < 0), which no image evidence can support. ``nan_occluded=True`` also sets NaN where
the surface point is hidden in the right view by a nearer surface.
"""
import numpy as np
from torch.utils.data import Dataset

from .render import object_layer, render_stereo, render_view, out_of_frame, to_uint8
from .sample import DOMAIN_SYNTHETIC, make_sample
from .scene import plane_slope, unbounded_plane
from .seeding import derive_rng
from .shapes import blob_mask, ellipse_mask, polygon_mask, thin_mask
from .textures import synthetic_texture

SYNTHETIC_SPLITS = {"train": 0, "test": 1}
DEFAULT_MAX_DISPARITY_FRACTION = 0.25  # max_disparity = width / 4

# FlyingThings3D-80 (the paper, Sec. 5.1): keep pairs whose max disparity is <= 80 px at
# 768 px width (after resizing 960 -> 768). The analogue at another width scales with it.
FT3D80_MAX_DISPARITY = 80.0
FT3D80_WIDTH = 768


def flyingthings3d_80_threshold(width: int) -> float:
    """The FlyingThings3D-80 threshold scaled to ``width``: 80 * width / 768 px."""
    return FT3D80_MAX_DISPARITY * width / FT3D80_WIDTH


_SOLIDS = (polygon_mask, ellipse_mask, blob_mask)
_SCENE_SCALE = (0.2, 1.0)        # the scene's largest disparity / max_disparity, uniform
_BACKGROUND_SPAN = 0.5           # background centre within 0..0.5 of the scene's largest
_BACKGROUND_SLOPE = 0.1          # |grad d| of the background, px per px
_OBJECT_SCALE = (0.1, 0.45)      # large objects: radius / min(H, W), log-uniform
_SMALL_SCALE = (0.015, 0.05)     # small objects
_THIN_SCALE = (0.1, 0.45)        # thin structures: half length / min(H, W)
_THIN_WIDTH = (1.5, 5.0)         # thin structures: width in px, log-uniform
_KIND_WEIGHTS = {"solid": 0.6, "small": 0.22, "thin": 0.18}
_MAX_SLOPE = 0.3                 # |grad d| of a planar part, px per px
_MAX_BEND = 0.2                  # |curvature| x radius: the bulge is <= 0.1 radius px deep
_CURVED = 0.4                    # fraction of solid objects that are curved patches


def _curvature(rng, radius):
    """(kxx, kxy, kyy) of a dome, bowl, saddle or cylinder with principal curvatures of
    magnitude <= _MAX_BEND / radius, at a random orientation."""
    k1, k2 = rng.uniform(-_MAX_BEND, _MAX_BEND, 2) / radius
    if rng.random() < 0.3:
        k2 = 0.0  # a cylinder (pipes, cans, bent sheets)
    theta = rng.uniform(0, np.pi)
    cos, sin = np.cos(theta), np.sin(theta)
    return (k1 * cos * cos + k2 * sin * sin, (k1 - k2) * sin * cos, k1 * sin * sin + k2 * cos * cos)


def _object(rng, height, width, low, high):
    """One flying object with its disparity surface kept within [low, high] on its disc."""
    shortest = min(height, width)
    kind = rng.choice(list(_KIND_WEIGHTS), p=np.array(list(_KIND_WEIGHTS.values())))
    if kind == "thin":
        radius = shortest * rng.uniform(*_THIN_SCALE)
        thickness = float(np.exp(rng.uniform(*np.log(_THIN_WIDTH))))
        shape = lambda r, size, rad: thin_mask(r, size, rad, thickness,  # noqa: E731
                                                bends=int(r.integers(0, 3)))
    else:
        scale = _OBJECT_SCALE if kind == "solid" else _SMALL_SCALE
        radius = shortest * float(np.exp(rng.uniform(*np.log(scale))))
        shape = _SOLIDS[int(rng.integers(len(_SOLIDS)))]
    radius = max(radius, 3.0) if kind != "thin" else max(radius, thickness + 2.0)
    cx = rng.uniform(-0.1, 1.1) * width
    cy = rng.uniform(-0.1, 1.1) * height
    disparity = rng.uniform(low, high)
    curvature = (0.0, 0.0, 0.0)
    bulge = 0.0
    if kind == "solid" and rng.random() < _CURVED:
        curvature = _curvature(rng, radius)
        bulge = 0.5 * _MAX_BEND * radius
    slope = (0.0, 0.0)
    if rng.random() < 0.7:
        # the planar part gets the room the bulge leaves: the surface stays within [low, high]
        slope = plane_slope(rng, disparity, radius, low + bulge, high - bulge, _MAX_SLOPE)
    raster = 2 * int(np.ceil(radius)) + 3
    mask = shape(rng, raster, radius)
    layer = object_layer(cx, cy, radius, rng.uniform(0, 2 * np.pi), disparity, slope, mask,
                         curvature=curvature)
    if layer.curved:
        d_lo, d_hi = layer.disparity_range()
        # squeeze the patch back into [low, high] if its bulge pushed it out
        layer.a += max(low - d_lo, 0.0) - max(d_hi - high, 0.0)
    return layer


def sample_synthetic_scene(geometry_rng, height, width, max_disparity, num_objects):
    """Layers (without textures) of one scene."""
    scene_max = max_disparity * geometry_rng.uniform(*_SCENE_SCALE)
    background_centre = geometry_rng.uniform(0.0, _BACKGROUND_SPAN) * scene_max
    background_top = min(background_centre + 0.1 * scene_max, scene_max)
    background = unbounded_plane(
        geometry_rng, height, width, max_disparity, centre=background_centre,
        low=max(background_centre - 0.1 * scene_max, 0.0), high=background_top,
        max_slope=_BACKGROUND_SLOPE)
    layers = [background]
    count = int(geometry_rng.integers(num_objects[0], num_objects[1] + 1))
    for _ in range(count):
        layers.append(_object(geometry_rng, height, width, background_top, scene_max))
    return layers


class SyntheticStereo(Dataset):
    """Procedural synthetic stereo pairs, domain ``"synthetic"``, with ground truth.

    Args:
        num_pairs: dataset length.
        height, width: image size (default 320 x 320).
        max_disparity: largest disparity a scene can have, px (default width / 4).
        seed: user seed; pair ``i`` depends only on (seed, split, i) (and the size options).
        split: ``"train"`` or ``"test"`` (disjoint random streams).
        num_objects: (min, max) number of flying objects per scene (default 25..45).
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
                 num_objects=(25, 45), max_disparity_filter=None, nan_occluded: bool = False,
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
