"""Target domain: smartphone-like stereo pairs whose ground truth never reaches training.

Stands in for the paper's smartphone pairs (Sec. 3, 5.1: two rear cameras, 1024 x 1024
captures rectified and resized to 768 x 768; 1900 / 320 / 320 pairs for training / validation /
testing, no ground truth; "stereo pairs of smartphones have small disparity values"). The domain
is built from what such a phone and its scenes physically are, and was fixed before any
adaptation method was run on it (``docs/phone_domain.md`` gives every parameter's reason):

* geometry from the camera: each pair draws a phone (the wide camera's focal length f =
  0.70..0.80 W, a baseline B = 1..2 cm) and a metric daily scene; disparity is d = f B / Z
  exactly (a plane's inverse depth is affine in the image, so every surface is a renderer
  plane). Nothing is nearer than 0.16 m, so d <= 0.8 W x 0.02 m / 0.16 m = 0.1 W: 77 px at
  768 (inside the paper's 80 px filter of the source), 32 px at 320; the background at
  1..5 m is at 0.45..5 px at 320;
* close-range scenes: a desk, a shelf, a plant or a kitchen counter: a background wall, a
  support plane (desk, counter, shelf board) seen from a phone pitched down at it, objects
  standing or lying on it or in front of the wall, sized by their metric size and depth;
* what the source covers only rarely (``zole.data.phone_content``): thin structures (pens,
  cables, wires, stems with leaves, tufts of hair-like strands) 1.5..4 px wide at 320 px width,
  fine detail (text-like print, fine fabric and grain at 1.5..4 px) beside the indoor textures;
* all seen through a :class:`~zole.data.phone_camera.PhoneCamera` (noise, Bayer, vignetting,
  defocus, per-camera exposure / white balance / tone, rectification error, JPEG).

Sizes are fractions of the width, so a pair at any H x W is the same scene (CPU default 320 x
320). Splits of 400 / 48 / 48 pairs (``PHONE_SPLIT_SIZES``); pair ``i`` of a split depends only
on (seed, split, i) and the size options, and the three splits draw from disjoint streams.

Ground truth: ``PhoneStereo`` returns ``disp=None`` always, whatever the split. The hidden
left-view disparity (ideal rectified geometry, NaN where the match x - d leaves the right
image, as in ``zole.data.synthetic``) is available only through :class:`PhoneGroundTruth` /
:func:`phone_ground_truth`, separate objects meant for evaluation code; they re-render the
scene geometry (not its textures), so they never hold images.
"""
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
from torch.utils.data import Dataset

from .phone_camera import FOCAL_FRACTION_RANGE, PhoneCamera
from .phone_content import (MIN_STROKE, REFERENCE_WIDTH, parts_extent, parts_mask, plant_stems,
                            sagging_curve, smooth_curve, texture_at_scale, tuft_parts)
from .render import (PlanarLayer, StereoRender, object_layer, plane_layer, render_stereo,
                     render_view)
from .sample import DOMAIN_TARGET, make_sample
from .scene import PLANE_MARGIN
from .seeding import derive_rng
from .shapes import blob_mask, ellipse_mask, rounded_rect_mask

PHONE_SPLITS = {"train": 0, "val": 1, "test": 2}
PHONE_SPLIT_SIZES = {"train": 400, "val": 48, "test": 48}

# Two rear cameras of 2017-era phones sit 1..2 cm apart (iPhone 7 Plus ~1.0 cm, Huawei P9 /
# Mate 9 ~1.0..1.5 cm, Xiaomi Mi 6 / OnePlus 5 ~1.5..2 cm).
BASELINE_RANGE_M = (0.010, 0.020)
# The nearest surface a phone stereo pair resolves: close to the lenses' closest focus (~0.1 m)
# and to the nearest a hand-held phone frames daily objects; 0.16 m puts the largest disparity
# at 0.1 W, inside the paper's 80 px at 768 (Sec. 5.1), the reason it filters the source so.
NEAREST_M = 0.16
PHONE_MAX_DISPARITY_FRACTION = FOCAL_FRACTION_RANGE[1] * BASELINE_RANGE_M[1] / NEAREST_M
THIN_WIDTH = (1.5, 4.0)  # px at REFERENCE_WIDTH, log-uniform: pens, cables, stems, wires
_SUPPORT_HEADROOM = 0.9  # support planes stay below 0.9 of the cap: lying objects fit above
_MIN_FORESHORTENING = 0.3  # a tilted object's disparity stays >= 0.3 of its centre's
_MAX_OBLIQUITY = 70.0      # deg between a bounded surface's normal and the line of sight


@dataclass(frozen=True)
class SceneKind:
    """One kind of daily close-range scene; lengths in metres, angles in degrees, counts as
    inclusive (low, high) ranges, materials as ((name, weight), ...)."""
    name: str
    pitch: tuple            # camera pitched down by this much (negative: up)
    wall: tuple             # depth of the background along the optical axis, log-uniform
    support: float          # probability of a support plane below (desk, counter, board)
    camera_height: tuple    # camera above the support plane
    upper_board: float      # probability of a shelf board above the camera
    objects: tuple
    thin: tuple
    plants: tuple
    tufts: tuple
    wall_materials: tuple
    support_materials: tuple
    object_materials: tuple
    thin_kinds: tuple       # ((kind, weight), ...) of pen, cable, wire, stem


SCENE_KINDS = (
    # a desk seen from a seated person's hand: pitched down, the desk filling the lower image
    SceneKind("desk", pitch=(20, 50), wall=(0.8, 3.0), support=1.0, camera_height=(0.2, 0.5),
              upper_board=0.0, objects=(2, 5), thin=(2, 5), plants=(0, 1), tufts=(0, 1),
              wall_materials=(("indoor", 0.6), ("grain", 0.4)),
              support_materials=(("indoor", 0.7), ("fabric", 0.15), ("grain", 0.15)),
              object_materials=(("indoor", 0.35), ("print", 0.35), ("fabric", 0.15),
                                ("grain", 0.15)),
              thin_kinds=(("pen", 0.35), ("cable", 0.4), ("wire", 0.15), ("stem", 0.1))),
    # a bookshelf at eye level: a back panel close behind, boards below and above
    SceneKind("shelf", pitch=(-10, 15), wall=(0.35, 1.2), support=0.8, camera_height=(0.05, 0.3),
              upper_board=0.5, objects=(3, 7), thin=(1, 3), plants=(0, 1), tufts=(0, 1),
              wall_materials=(("indoor", 0.7), ("grain", 0.3)),
              support_materials=(("indoor", 1.0),),
              object_materials=(("print", 0.5), ("indoor", 0.3), ("fabric", 0.2)),
              thin_kinds=(("cable", 0.4), ("pen", 0.2), ("wire", 0.2), ("stem", 0.2))),
    # a house plant in a room: many stems and leaves in front of a far background
    SceneKind("plant", pitch=(0, 35), wall=(1.0, 5.0), support=0.6, camera_height=(0.2, 0.6),
              upper_board=0.0, objects=(0, 2), thin=(1, 3), plants=(1, 2), tufts=(0, 2),
              wall_materials=(("indoor", 0.6), ("grain", 0.4)),
              support_materials=(("indoor", 0.6), ("fabric", 0.2), ("grain", 0.2)),
              object_materials=(("indoor", 0.5), ("print", 0.2), ("fabric", 0.3)),
              thin_kinds=(("stem", 0.6), ("wire", 0.2), ("cable", 0.2))),
    # a kitchen counter against a tiled wall: bottles, jars, utensils
    SceneKind("kitchen", pitch=(15, 45), wall=(0.5, 1.5), support=1.0,
              camera_height=(0.25, 0.5), upper_board=0.0, objects=(2, 5), thin=(1, 4),
              plants=(0, 1), tufts=(0, 1),
              wall_materials=(("indoor", 1.0),),
              support_materials=(("indoor", 0.7), ("grain", 0.3)),
              object_materials=(("indoor", 0.5), ("print", 0.3), ("plain", 0.2)),
              thin_kinds=(("pen", 0.4), ("cable", 0.3), ("wire", 0.3))),
)

_OBJECT_SIZE_M = (0.05, 0.30)   # mugs, jars, books, boxes, bottles, picture frames
_OBJECT_THICKNESS_M = (0.002, 0.04)  # lying objects: paper .. a book
_PEN_LENGTH_M = (0.10, 0.20)
_PLANT_HEIGHT_M = (0.15, 0.5)
_TUFT_LENGTH_M = (0.04, 0.15)
_UPRIGHT_YAW = 45.0    # deg: objects face the camera within this
_FLOAT_TILT = 25.0     # deg: objects in front of the wall tilt up/down within this
_WALL_YAW = 35.0       # deg: the wall is seen within this of square-on


@dataclass(frozen=True)
class PhoneRig:
    """The phone of one pair: focal length ``focal`` px, baseline ``baseline`` m, image size, and
    the largest disparity its scenes may reach (``cap`` px, the nearest depth f B / cap)."""
    focal: float
    baseline: float
    height: int
    width: int
    cap: float

    @property
    def fb(self) -> float:
        return self.focal * self.baseline

    @property
    def scale(self) -> float:
        return self.width / REFERENCE_WIDTH

    def principal(self):
        return (self.width - 1) / 2.0, (self.height - 1) / 2.0

    def corners(self):
        """(u, v) of the corners of what the views can see, about the principal point: the
        right view sees up to ``cap`` px beyond the left frame, plus the scene margin."""
        x0, y0 = self.principal()
        us = (-x0 - PLANE_MARGIN, self.width - 1 - x0 + self.cap + PLANE_MARGIN)
        vs = (-y0 - PLANE_MARGIN, self.height - 1 - y0 + PLANE_MARGIN)
        return np.array([(u, v) for u in us for v in vs])


def _log_uniform(rng, low, high):
    return float(np.exp(rng.uniform(np.log(low), np.log(high))))


def _choose(rng, weighted):
    names = [name for name, _ in weighted]
    weights = np.array([w for _, w in weighted], dtype=np.float64)
    return names[int(rng.choice(len(names), p=weights / weights.sum()))]


def _camera_rotation(pitch, roll):
    """World -> camera rotation (rows: the camera's x, y, z axes in a level world frame with
    x right, y down, z forward), for a camera pitched down by ``pitch`` and rolled by ``roll``
    (radians)."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    x, y, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, cp, -sp]), np.array([0.0, sp, cp])
    cr, sr = np.cos(roll), np.sin(roll)
    return np.stack([cr * x + sr * y, -sr * x + cr * y, z])


class _Plane:
    """A 3-D plane n . X = h in the camera frame (h > 0); its disparity is affine in the image,
    d(u, v) = (B / h) (n_x u + n_y v + n_z f) about the principal point (d = f B / Z)."""

    def __init__(self, rig: PhoneRig, normal, distance):
        normal = np.asarray(normal, dtype=np.float64)
        normal = normal / np.linalg.norm(normal)
        if distance < 0:
            normal, distance = -normal, -distance
        self.rig, self.normal, self.distance = rig, normal, float(distance)

    @classmethod
    def through(cls, rig, normal, x, y, depth):
        """The plane with ``normal`` through the surface point seen at (x, y) at ``depth``."""
        x0, y0 = rig.principal()
        point = depth * np.array([(x - x0) / rig.focal, (y - y0) / rig.focal, 1.0])
        ray = point / np.linalg.norm(point)
        normal = np.asarray(normal, dtype=np.float64)
        normal = normal if np.dot(normal, ray) > 0 else -normal
        # seen no more obliquely than _MAX_OBLIQUITY from the line of sight: a surface seen
        # edge-on would cover no pixels yet fold the right view (|dd/dx| -> 1)
        for _ in range(20):
            if np.dot(normal, ray) >= np.cos(np.radians(_MAX_OBLIQUITY)):
                break
            normal = 0.8 * normal / np.linalg.norm(normal) + 0.2 * ray
        normal = normal / np.linalg.norm(normal)
        return cls(rig, normal, float(np.dot(normal, point)))

    def coefficients(self):
        """(a, b, c): d = a + b u + c v."""
        s = self.rig.baseline / self.distance
        return s * self.normal[2] * self.rig.focal, s * self.normal[0], s * self.normal[1]

    def disparity(self, x, y):
        x0, y0 = self.rig.principal()
        a, b, c = self.coefficients()
        return a + b * (x - x0) + c * (y - y0)

    def at_corners(self):
        a, b, c = self.coefficients()
        corners = self.rig.corners()
        return a + b * corners[:, 0] + c * corners[:, 1]

    def layer(self) -> PlanarLayer:
        a, b, c = self.coefficients()
        x0, y0 = self.rig.principal()
        return plane_layer(a, b, c, x0, y0, -PLANE_MARGIN, -PLANE_MARGIN)

    def bounded_layer(self, cx, cy, radius, angle, mask, lying=False) -> PlanarLayer:
        """A bounded layer on this plane. Where the views can see it, its disparity stays <= the
        cap, and (unless it lies on a support, parallel to it) >= 0.3 of its centre's: the
        plane's slope about the centre is flattened if needed (a less tilted surface)."""
        rig = self.rig
        a = min(float(self.disparity(cx, cy)), rig.cap)
        _, b, c = self.coefficients()
        factor = 1.0
        corners = rig.corners()
        x0, y0 = rig.principal()
        # the footprint's bounding box within what the views see (d is affine: extremes at corners)
        xs = np.clip([cx - radius, cx + radius], x0 + corners[:, 0].min(), x0 + corners[:, 0].max())
        ys = np.clip([cy - radius, cy + radius], y0 + corners[:, 1].min(), y0 + corners[:, 1].max())
        rise = max(b * (x - cx) + c * (y - cy) for x in xs for y in ys)
        if a + rise > rig.cap:
            factor = (rig.cap - a) / rise
        if not lying:
            spread = radius * float(np.hypot(b, c))
            if spread > (1.0 - _MIN_FORESHORTENING) * a:
                factor = min(factor, (1.0 - _MIN_FORESHORTENING) * a / spread)
        return object_layer(cx, cy, radius, angle, a, (b * factor, c * factor), mask)


@dataclass
class PhoneScene:
    """Layers of one scene (first the background wall), each layer's material, the phone."""
    kind: str
    rig: PhoneRig
    layers: List[PlanarLayer]
    materials: List[str]
    thin: List[bool]  # whether each layer is a thin structure (stroked parts)


class _SceneBuilder:
    def __init__(self, rng, rig: PhoneRig, kind: SceneKind):
        self.rng, self.rig, self.kind = rng, rig, kind
        self.layers, self.materials, self.thin = [], [], []
        self.rotation = _camera_rotation(np.radians(rng.uniform(*kind.pitch)),
                                         np.radians(rng.uniform(-5.0, 5.0)))
        self.unbounded = []   # (plane, is_support)

    # --- planes
    def add_wall(self):
        rng, kind = self.rng, self.kind
        yaw = np.radians(rng.uniform(-_WALL_YAW, _WALL_YAW))
        normal = self.rotation @ np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        # the wall must stay in front of every ray the views see (d > 0 over the corners):
        # otherwise turn it towards square-on
        axis = np.array([0.0, 0.0, 1.0])
        for _ in range(20):
            dots = self.rig.corners() @ normal[:2] + normal[2] * self.rig.focal
            if dots.min() >= 0.3 * normal[2] * self.rig.focal:
                break
            normal = 0.7 * normal + 0.3 * axis
            normal /= np.linalg.norm(normal)
        depth = _log_uniform(rng, *kind.wall)
        wall = _Plane(self.rig, normal, depth * normal[2])
        top = wall.at_corners().max()
        if top > self.rig.cap:  # nearer than the phone's nearest: push it back
            wall = _Plane(self.rig, normal, wall.distance * top / self.rig.cap)
        self._add(wall.layer(), _choose(rng, kind.wall_materials))
        self.unbounded.append((wall, False))

    def add_support(self, above=False):
        """A horizontal plane below the camera (desk, counter, board) or above it (a board)."""
        rng = self.rng
        normal = self.rotation @ np.array([0.0, -1.0 if above else 1.0, 0.0])
        height = (rng.uniform(0.15, 0.4) if above else rng.uniform(*self.kind.camera_height))
        plane = _Plane(self.rig, normal, height)
        top = plane.at_corners().max()
        if top > _SUPPORT_HEADROOM * self.rig.cap:  # lift the camera: nothing nearer than cap
            plane = _Plane(self.rig, normal, height * top / (_SUPPORT_HEADROOM * self.rig.cap))
        self._add(plane.layer(), _choose(rng, self.kind.support_materials))
        self.unbounded.append((plane, not above))

    def _add(self, layer, material, thin=False):
        self.layers.append(layer)
        self.materials.append(material)
        self.thin.append(thin)

    # --- placement
    def _front(self, x, y):
        """(plane, is_support) of the nearest unbounded plane at image point (x, y)."""
        return max(self.unbounded, key=lambda entry: entry[0].disparity(x, y))

    def _floating_depth(self, x, y):
        """A depth in front of the background at (x, y), log-uniform from 0.2 m."""
        wall_depth = self.rig.fb / self.unbounded[0][0].disparity(x, y)
        nearest = max(0.2, self.rig.fb / self.rig.cap)
        far = max(min(0.9 * wall_depth, 2.5), nearest * 1.05)
        return _log_uniform(self.rng, nearest, far)

    def _site(self, lying_chance):
        """Where an object goes: (x, y, depth, support plane or None, lying). On the support at
        its base point if the support is what is seen there, else in front of the wall."""
        rng, rig = self.rng, self.rig
        x = rng.uniform(0.08, 0.92) * rig.width
        if any(is_support for _, is_support in self.unbounded):
            y = rng.uniform(0.4, 1.0) * rig.height
            plane, is_support = self._front(x, y)
            if is_support:
                return x, y, rig.fb / float(plane.disparity(x, y)), plane, \
                    rng.random() < lying_chance
        y = rng.uniform(0.1, 0.9) * rig.height
        return x, y, self._floating_depth(x, y), None, False

    def _facing_normal(self, tilt):
        rng = self.rng
        yaw = np.radians(rng.uniform(-_UPRIGHT_YAW, _UPRIGHT_YAW))
        pitch = np.radians(rng.uniform(-tilt, tilt))
        return self.rotation @ np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch),
                                         np.cos(yaw) * np.cos(pitch)])

    def _surface(self, x, y, depth, support, lying, lift, tilt=_FLOAT_TILT):
        """The plane of something at (x, y, depth): ``lift`` m above the support if lying on
        it, upright (vertical, facing the camera) if standing on it, else facing the camera."""
        if lying:
            return _Plane(self.rig, support.normal, support.distance - lift)
        return _Plane.through(self.rig, self._facing_normal(0.0 if support is not None else tilt),
                              x, y, depth)

    # --- contents
    def add_object(self):
        rng, rig = self.rng, self.rig
        x, y, depth, support, lying = self._site(lying_chance=0.35)
        size = _log_uniform(rng, *_OBJECT_SIZE_M)
        radius = float(np.clip(rig.focal * size / (2 * depth), max(0.02 * rig.width, 3.0),
                               0.5 * rig.width))
        thickness = min(_log_uniform(rng, *_OBJECT_THICKNESS_M),
                        0.1 * (support.distance if support is not None else 1.0))
        plane = self._surface(x, y, depth, support, lying, thickness)
        if support is not None and not lying:
            y -= 0.85 * radius  # it stands on its base point
        shape = int(rng.choice(3, p=(0.5, 0.3, 0.2)))
        raster = 2 * int(np.ceil(radius)) + 3
        if shape == 0:
            mask = rounded_rect_mask(rng, raster, radius)   # books, boxes, screens, frames
        elif shape == 1:
            mask = ellipse_mask(rng, raster, radius, min_axis=0.4)  # mugs, plates, jars
        else:
            mask = blob_mask(rng, raster, radius, harmonics=3, wobble=0.25)  # bags, cloth, fruit
        # standing things stand upright; lying ones lie at any angle
        angle = rng.uniform(0, 2 * np.pi) if lying or support is None else rng.uniform(-0.15, 0.15)
        self._add(plane.bounded_layer(x, y, radius, angle, mask, lying),
                  _choose(rng, self.kind.object_materials))

    def _stroke_width(self, low=THIN_WIDTH[0], high=THIN_WIDTH[1]):
        return max(_log_uniform(self.rng, low, high) * self.rig.scale, MIN_STROKE)

    def add_thin(self):
        """A pen, cable, wire or bare stem: a thin stroke 1.5..4 px wide at 320 px width (2..15
        mm things at their depths: f w / Z)."""
        rng, rig = self.rng, self.rig
        kind = _choose(rng, self.kind.thin_kinds)
        x, y, depth, support, lying = self._site(lying_chance=0.6)
        width = self._stroke_width()
        if kind == "pen":
            length = rig.focal * _log_uniform(rng, *_PEN_LENGTH_M) / depth
            angle = rng.uniform(0, 2 * np.pi)
            points = np.array([[x, y], [x + length * np.cos(angle), y + length * np.sin(angle)]])
            material = _choose(rng, (("plain", 0.7), ("print", 0.3)))
        elif kind == "cable" and lying:
            length = min(rig.focal * rng.uniform(0.3, 1.0) / depth, 1.2 * rig.width)
            points = smooth_curve(rng, (x, y), rng.uniform(0, 2 * np.pi), length,
                                  rng.uniform(-3.0, 3.0) / length, rng.uniform(0.1, 0.6))
            material = "plain"
        elif kind in ("cable", "wire"):
            # hung or stretched across part of the view
            span = rng.uniform(0.3, 0.9) * rig.width
            angle = rng.uniform(-0.6, 0.6) + (0.0 if rng.random() < 0.7 else np.pi / 2)
            start = np.array([x, y]) - 0.5 * span * np.array([np.cos(angle), np.sin(angle)])
            end = start + span * np.array([np.cos(angle), np.sin(angle)])
            sag = span * (rng.uniform(0.02, 0.2) if kind == "cable" else rng.uniform(0.0, 0.02))
            points = sagging_curve(rng, start, end, sag)
            if kind == "wire":
                width = self._stroke_width(THIN_WIDTH[0], 2.0)
            material = "plain"
            lying, support = False, None
        else:  # a bare stem or twig rising from its base
            length = rig.focal * rng.uniform(0.1, 0.4) / depth
            points = smooth_curve(rng, (x, y), -np.pi / 2 + rng.uniform(-0.8, 0.8), length,
                                  rng.uniform(-2.0, 2.0) / length, rng.uniform(0.0, 0.2))
            material = "leaf"
            lying = False
        plane = self._surface(x, y, depth, support, lying, lift=0.003)
        self._add_parts(plane, [("stroke", points, width)], material, lying)

    def _add_parts(self, plane, parts, material, lying=False):
        cx, cy, radius = parts_extent(parts)
        mask = parts_mask(parts, cx, cy, radius)
        self._add(plane.bounded_layer(cx, cy, radius, 0.0, mask, lying), material, thin=True)

    def add_plant(self):
        """A plant: 3..8 stems with leaves, split into a front and a back layer (depths 5..25%
        apart: the leaves occlude each other), in a pot if it stands on the support."""
        rng, rig = self.rng, self.rig
        x, y, depth, support, _ = self._site(lying_chance=0.0)
        height = min(rig.focal * _log_uniform(rng, *_PLANT_HEIGHT_M) / depth, 0.6 * rig.height)
        base_y = y
        if support is not None and rng.random() < 0.7:
            pot = max(0.25 * height, 3.0)
            plane = self._surface(x, y, depth, support, False, 0.0)
            raster = 2 * int(np.ceil(pot)) + 3
            self._add(plane.bounded_layer(x, y - 0.85 * pot, pot, rng.uniform(-0.1, 0.1),
                                          rounded_rect_mask(rng, raster, pot)),
                      _choose(rng, self.kind.object_materials))
            base_y = y - 1.5 * pot
        stems = plant_stems(rng, (x, base_y), height, self._stroke_width(1.5, 3.0))
        back = depth * rng.uniform(1.05, 1.25)
        for group, group_depth in ((stems[1::2], back), (stems[0::2], depth)):
            if not group:
                continue
            plane = _Plane.through(rig, self._facing_normal(15.0), x, base_y, group_depth)
            self._add_parts(plane, [part for stem in group for part in stem], "leaf")

    def add_tuft(self):
        """Hair-like strands (hair, a brush, fur, grass) 1.5..2 px wide at 320 px width."""
        rng, rig = self.rng, self.rig
        x, y, depth, support, lying = self._site(lying_chance=0.5)
        length = min(rig.focal * _log_uniform(rng, *_TUFT_LENGTH_M) / depth, 0.4 * rig.width)
        parts = tuft_parts(rng, (x, y), length, self._stroke_width(1.5, 2.0))
        plane = self._surface(x, y, depth, support, lying, lift=0.005)
        self._add_parts(plane, parts, "hair", lying)


def sample_phone_rig(rng, height, width, max_disparity=None) -> PhoneRig:
    """A phone: f from the wide camera's field of view, a baseline, and the disparity cap: the
    nearest depth NEAREST_M, or ``max_disparity`` px if that is smaller."""
    focal = rng.uniform(*FOCAL_FRACTION_RANGE) * width
    baseline = rng.uniform(*BASELINE_RANGE_M)
    cap = focal * baseline / NEAREST_M
    if max_disparity is not None:
        cap = min(cap, float(max_disparity))
    return PhoneRig(focal, baseline, int(height), int(width), cap)


def sample_phone_scene(rng, height, width, max_disparity=None) -> PhoneScene:
    """Layers (without textures) of one phone scene, drawn from ``rng`` alone."""
    rig = sample_phone_rig(rng, height, width, max_disparity)
    kind = SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
    builder = _SceneBuilder(rng, rig, kind)
    builder.add_wall()
    if rng.random() < kind.support:
        builder.add_support()
    if rng.random() < kind.upper_board:
        builder.add_support(above=True)
    counts = [int(rng.integers(low, high + 1)) for low, high in
              (kind.objects, kind.plants, kind.thin, kind.tufts)]
    # objects and plants first, thin things after: their order in the list does not matter to
    # the z-buffer, only to the texture streams (layer index k)
    for adder, count in zip((builder.add_object, builder.add_plant, builder.add_thin,
                             builder.add_tuft), counts):
        for _ in range(count):
            adder()
    return PhoneScene(kind.name, rig, builder.layers, builder.materials, builder.thin)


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
        if max_disparity is not None and not max_disparity > 0:
            raise ValueError(f"max_disparity must be > 0 or None, got {max_disparity}")
        self.split, self.num_pairs, self.seed = split, num_pairs, seed
        self.height, self.width = int(height), int(width)
        self.max_disparity = None if max_disparity is None else float(max_disparity)

    def keys(self, index):
        if not 0 <= index < self.num_pairs:
            raise IndexError(f"index {index} out of range for {self.num_pairs} {self.split} pairs")
        return (self.seed, PHONE_SPLITS[self.split], index)

    def scene(self, index) -> PhoneScene:
        return sample_phone_scene(derive_rng("phone-geometry", *self.keys(index)),
                                  self.height, self.width, self.max_disparity)

    def render(self, scene: PhoneScene, index, with_colour, with_occlusion=False) -> StereoRender:
        keys = self.keys(index)

        def texture(k, rows, cols):
            return texture_at_scale(scene.materials[k], derive_rng("phone-texture", *keys, k),
                                    rows, cols, scene.rig.scale)

        return render_stereo(scene.layers, self.height, self.width, texture_fn=texture,
                             with_colour=with_colour, with_occlusion=with_occlusion)


class PhoneStereo(Dataset):
    """Smartphone-like pairs, domain ``"target"``, ``disp`` always None.

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        num_pairs: length; default ``PHONE_SPLIT_SIZES[split]`` (400 / 48 / 48).
        height, width: image size (default 320 x 320).
        max_disparity: optional cap on the scenes' disparity, px (default None: the phone's
            own, f B / 0.16 m <= 0.1 width); a smaller cap keeps every surface farther away.
        camera: the :class:`PhoneCamera` (default degradations; ``PhoneCamera.clean()`` = none).
        seed: user seed.
    """

    def __init__(self, split: str = "train", num_pairs: int = None, height: int = 320,
                 width: int = 320, max_disparity: Optional[float] = None,
                 camera: PhoneCamera = None, seed: int = 0):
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
        scenes = self._scenes
        scene = scenes.scene(index)
        pair = scenes.render(scene, index, with_colour=True)
        maps = (None, None)
        if self.camera.uses_depth:
            # the defocus of each camera follows the depth of what that camera sees
            right = render_view(scene.layers, scenes.height, scenes.width, "right",
                                with_colour=False)[1]
            maps = (pair.disp, right)
        camera_rng = derive_rng("phone-camera", *scenes.keys(index))
        left, right = self.camera.apply(pair.left, pair.right, camera_rng, *maps)
        return make_sample(left, right, None, f"phone/{self.split}/{index:06d}", DOMAIN_TARGET)


class PhoneGroundTruth:
    """Hidden ground truth of a :class:`PhoneStereo` split, for evaluation only.

    ``PhoneGroundTruth(split, ...)[i]`` is the float32 H x W positive left-view disparity of
    ``PhoneStereo(split, ...)[i]`` with the same size options and seed (the camera does not
    change it), NaN where the match leaves the right image. Not a torch Dataset on purpose: it
    is not meant to be wrapped into a training loader.
    """

    def __init__(self, split: str = "test", num_pairs: int = None, height: int = 320,
                 width: int = 320, max_disparity: Optional[float] = None, seed: int = 0):
        self._scenes = _PhoneScenes(split, num_pairs, height, width, max_disparity, seed)

    @classmethod
    def for_dataset(cls, dataset: PhoneStereo) -> "PhoneGroundTruth":
        scenes = dataset._scenes
        return cls(scenes.split, scenes.num_pairs, scenes.height, scenes.width,
                   scenes.max_disparity, scenes.seed)

    def __len__(self):
        return self._scenes.num_pairs

    def __getitem__(self, index: int) -> np.ndarray:
        scene = self._scenes.scene(index)
        pair = self._scenes.render(scene, index, with_colour=False)
        disp = pair.disp.copy()
        disp[pair.out_of_frame] = np.nan
        return disp

    def scene(self, index: int) -> PhoneScene:
        """The scene of pair ``index`` (layers, materials, phone): for statistics and tests."""
        return self._scenes.scene(index)

    def render(self, index: int, with_occlusion: bool = True) -> StereoRender:
        """The ideal render of pair ``index`` (float colour before any camera, disparity,
        occlusion): what ``PhoneStereo`` with ``PhoneCamera.clean()`` quantises."""
        return self._scenes.render(self.scene(index), index, with_colour=True,
                                   with_occlusion=with_occlusion)


def phone_ground_truth(split: str, index: int, **options) -> np.ndarray:
    """``PhoneGroundTruth(split, **options)[index]``."""
    return PhoneGroundTruth(split, **options)[index]
