"""Rectified stereo rendering of planar textured layers with a z-buffer.

A scene is a list of :class:`PlanarLayer`. Layer k carries

* a disparity surface in LEFT-image coordinates,
  d_k(x, y) = a + b u + c v + (kxx u^2 + 2 kxy u v + kyy v^2) / 2 with u = x - cx, v = y - cy
  (a slanted plane when the curvature (kxx, kxy, kyy) is zero, else a curved patch: a dome,
  bowl, saddle or cylinder);
* object coordinates: raster (p, q) = to_raster @ (x, y, 1) for the left-image point (x, y);
  its texture and its mask are rasters in these coordinates, sampled bilinearly, so colour
  and outline are continuous functions of the surface point;
* a footprint: the disc of ``radius`` around (cx, cy), or ``radius=None`` for an unbounded
  plane (background wall, floor) that covers every pixel.

Rectified geometry (pixel centres at integer x, y): the surface point seen at left pixel x is
seen in the right view at x_right = x - d(x, y), same row. The right view is rendered by
inverting that relation for each surface: for a plane exactly,

    x_left = (x_right + a - b cx + c (y - cy)) / (1 - b),   d = x_left - x_right,

and for a curved patch by Newton's method on x_left - d(x_left, y) = x_right from that planar
solution (converged to float32 rounding: the surface never folds, |dd/dx| < 1 on its
footprint); then the layer's rasters are sampled at x_left: no nearest-pixel shift, exact at
any sub-pixel disparity. In each view the nearest surface wins: larger disparity = nearer
(z-buffer).
"""
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

_OCCLUSION_TOLERANCE = 1e-3  # px; float32 rounding where two planes meet
_NEWTON_STEPS = 6  # curved patches: |dd/dx| <= 0.6 converges to float32 rounding in 4


@dataclass
class PlanarLayer:
    """One planar surface of a scene (see the module docstring for the coordinates)."""
    a: float
    b: float
    c: float
    cx: float
    cy: float
    to_raster: np.ndarray            # 2 x 3 affine, left-image (x, y, 1) -> raster (p, q)
    radius: Optional[float] = None   # footprint disc around (cx, cy); None = unbounded
    mask: Optional[np.ndarray] = None     # float32 raster in 0..1, inside where >= 0.5
    texture: Optional[np.ndarray] = None  # float32 raster H x W x 3, BGR
    texture_origin: tuple = (0, 0)        # raster (p, q) of the texture's first pixel
    curvature: tuple = (0.0, 0.0, 0.0)    # (kxx, kxy, kyy), px of disparity per px^2

    def __post_init__(self):
        if not abs(self.b) < 1.0:
            raise ValueError(f"disparity slope b={self.b} must satisfy |b| < 1 (otherwise the "
                             f"surface folds over itself in the right view)")
        if (self.radius is None) != (self.mask is None):
            raise ValueError("a layer has both a footprint radius and a mask, or neither")
        self.curvature = tuple(float(k) for k in self.curvature)
        if self.curved:
            if self.radius is None:
                raise ValueError("only a bounded layer (with a footprint radius) may be curved")
            kxx, kxy, _ = self.curvature
            if not abs(self.b) + self.radius * float(np.hypot(kxx, kxy)) < 1.0:
                raise ValueError(f"curved layer folds in the right view: |b| + radius |(kxx, kxy)| "
                                 f"must be < 1 (b={self.b}, curvature={self.curvature}, "
                                 f"radius={self.radius})")

    @property
    def curved(self) -> bool:
        return any(k != 0.0 for k in self.curvature)

    def disparity(self, x, y):
        u, v = x - self.cx, y - self.cy
        d = self.a + self.b * u + self.c * v
        if self.curved:
            kxx, kxy, kyy = self.curvature
            d = d + 0.5 * (kxx * u * u + 2.0 * kxy * u * v + kyy * v * v)
        return d

    def left_x(self, x_right, y):
        """Left-image x of the surface point seen at (x_right, y) in the right view."""
        x_left = (x_right + (self.a - self.b * self.cx) + self.c * (y - self.cy)) / (1.0 - self.b)
        if self.curved:
            kxx, kxy, _ = self.curvature
            for _ in range(_NEWTON_STEPS):
                residual = x_left - self.disparity(x_left, y) - x_right
                slope = 1.0 - self.b - kxx * (x_left - self.cx) - kxy * (y - self.cy)
                # beyond the footprint the patch may fold: the iterate is kept within twice
                # the radius (such samples fall outside the mask and are never drawn)
                x_left = np.clip(x_left - residual / np.maximum(slope, 0.05),
                                 self.cx - 2 * self.radius, self.cx + 2 * self.radius)
        return x_left

    def disparity_range(self):
        """(min, max) of d over the footprint disc: the plane's extremes on a disc, widened by
        the largest |quadratic term| there for a curved patch (a bound, not the exact range)."""
        if self.radius is None:
            raise ValueError("an unbounded layer has no finite disparity range")
        spread = self.radius * float(np.hypot(self.b, self.c))
        if self.curved:
            kxx, kxy, kyy = self.curvature
            largest_eigenvalue = 0.5 * (abs(kxx + kyy) + np.hypot(kxx - kyy, 2 * kxy))
            spread += 0.5 * float(largest_eigenvalue) * self.radius ** 2
        return self.a - spread, self.a + spread

    def raster_coords(self, x, y):
        m = self.to_raster.astype(np.float32)
        p = m[0, 0] * x + m[0, 1] * y + m[0, 2]
        q = m[1, 0] * x + m[1, 1] * y + m[1, 2]
        shape = np.broadcast_shapes(np.shape(x), np.shape(y))
        return (np.ascontiguousarray(np.broadcast_to(p, shape), dtype=np.float32),
                np.ascontiguousarray(np.broadcast_to(q, shape), dtype=np.float32))

    def covers(self, p, q):
        if self.mask is None:
            return np.ones(p.shape, dtype=bool)
        return cv2.remap(self.mask, p, q, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0) >= 0.5

    def colour(self, p, q):
        if self.texture is None:
            raise ValueError("layer has no texture (scene sampled for disparity only)")
        p0, q0 = self.texture_origin
        return cv2.remap(self.texture, p - np.float32(p0), q - np.float32(q0), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)


def object_layer(cx, cy, radius, angle, disparity, slope, mask, texture=None,
                 curvature=(0.0, 0.0, 0.0)) -> PlanarLayer:
    """A bounded object: ``mask`` (square raster, shape inside ``radius`` of its centre) is
    rotated by ``angle`` and centred at (cx, cy); d = disparity + slope . (x - cx, y - cy)
    + the quadratic form of ``curvature`` (kxx, kxy, kyy) / 2."""
    size = mask.shape[0]
    if mask.shape != (size, size):
        raise ValueError(f"object mask must be square, got shape {mask.shape}")
    centre = (size - 1) / 2.0
    cos, sin = np.cos(angle), np.sin(angle)
    # p = cos (x - cx) + sin (y - cy) + centre ; q = -sin (x - cx) + cos (y - cy) + centre
    to_raster = np.array([[cos, sin, centre - cos * cx - sin * cy],
                          [-sin, cos, centre + sin * cx - cos * cy]])
    return PlanarLayer(disparity, slope[0], slope[1], cx, cy, to_raster, radius, mask, texture,
                       curvature=curvature)


def plane_layer(a, b, c, cx, cy, x_origin, y_origin, texture=None) -> PlanarLayer:
    """An unbounded plane; its texture raster starts at left-image point (x_origin, y_origin)."""
    to_raster = np.array([[1.0, 0.0, -x_origin], [0.0, 1.0, -y_origin]])
    return PlanarLayer(a, b, c, cx, cy, to_raster, None, None, texture)


def _clip_box(x_lo, x_hi, y_lo, y_hi, height, width):
    x0, x1 = max(int(np.floor(x_lo)), 0), min(int(np.ceil(x_hi)) + 1, width)
    y0, y1 = max(int(np.floor(y_lo)), 0), min(int(np.ceil(y_hi)) + 1, height)
    return None if x0 >= x1 or y0 >= y1 else (x0, x1, y0, y1)


def _footprint(layer: PlanarLayer, view: str, height: int, width: int):
    if layer.radius is None:
        return (0, width, 0, height)
    r = layer.radius
    if view == "left":
        return _clip_box(layer.cx - r, layer.cx + r, layer.cy - r, layer.cy + r, height, width)
    d_lo, d_hi = layer.disparity_range()
    return _clip_box(layer.cx - r - d_hi, layer.cx + r - d_lo, layer.cy - r, layer.cy + r,
                     height, width)


def _geometry_pass(layers, height: int, width: int, view: str):
    """Z-buffer of one view without colour: (disparity, owner, per-layer samples), samples[k]
    being (box, p, q), the raster coordinates of layer k over its footprint box, or None."""
    if view not in ("left", "right"):
        raise ValueError(f"view must be 'left' or 'right', got {view!r}")
    zbuf = np.full((height, width), -np.inf, dtype=np.float32)
    owner = np.full((height, width), -1, dtype=np.int32)
    samples = []
    for k, layer in enumerate(layers):
        box = _footprint(layer, view, height, width)
        samples.append(None)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        xs = np.arange(x0, x1, dtype=np.float32)[None, :]
        ys = np.arange(y0, y1, dtype=np.float32)[:, None]
        if view == "left":
            x_left = np.broadcast_to(xs, (y1 - y0, x1 - x0))
            disp = layer.disparity(x_left, ys)
        else:
            x_left = layer.left_x(xs, ys)
            disp = x_left - xs
        z = zbuf[y0:y1, x0:x1]
        nearer = disp > z
        if not nearer.any():
            continue
        p, q = layer.raster_coords(x_left, ys)
        hit = nearer & layer.covers(p, q)
        np.copyto(z, disp, where=hit)
        np.copyto(owner[y0:y1, x0:x1], k, where=hit)
        samples[-1] = (box, p, q)
    if (owner < 0).any():
        raise ValueError(f"scene leaves {(owner < 0).sum()} pixels of the {view} view uncovered "
                         f"(the first layer must be an unbounded background plane)")
    return zbuf, owner, samples


def _paint(layers, owner: np.ndarray, samples) -> np.ndarray:
    """Colour of one view from its geometry pass: each pixel takes its owner's texture."""
    colour = np.zeros(owner.shape + (3,), dtype=np.float32)
    for k, sample in enumerate(samples):
        if sample is None:
            continue
        (x0, x1, y0, y1), p, q = sample
        mine = owner[y0:y1, x0:x1] == k
        if mine.any():
            np.copyto(colour[y0:y1, x0:x1], layers[k].colour(p, q), where=mine[:, :, None])
    return colour


def render_view(layers, height: int, width: int, view: str, with_colour: bool = True):
    """Z-buffer render of one view.

    Returns (colour float32 H x W x 3 or None, disparity float32 H x W, owner int32 H x W):
    the winning layer's disparity (left view: d at the pixel; right view: the disparity of the
    surface point seen there) and its index.
    """
    zbuf, owner, samples = _geometry_pass(layers, height, width, view)
    colour = _paint(layers, owner, samples) if with_colour else None
    return colour, zbuf, owner


def occluded_in_right(layers, disp_left: np.ndarray) -> np.ndarray:
    """Bool H x W: the surface point of a left pixel is hidden in the right view, i.e. some
    layer covers the right-view point (x - d, y) with a disparity larger than d."""
    height, width = disp_left.shape
    occluded = np.zeros((height, width), dtype=bool)
    xs = np.arange(width, dtype=np.float32)[None, :]
    for layer in layers:
        if layer.radius is None:
            y0, y1 = 0, height
        else:
            y0 = max(int(np.floor(layer.cy - layer.radius)), 0)
            y1 = min(int(np.ceil(layer.cy + layer.radius)) + 1, height)
            if y0 >= y1:
                continue
        ys = np.arange(y0, y1, dtype=np.float32)[:, None]
        d = disp_left[y0:y1]
        x_right = xs - d
        x_left = layer.left_x(x_right, ys)
        in_front = (x_left - x_right) > d + _OCCLUSION_TOLERANCE
        if not in_front.any():
            continue
        p, q = layer.raster_coords(x_left, ys)
        occluded[y0:y1] |= in_front & layer.covers(p, q)
    return occluded


@dataclass
class StereoRender:
    """Everything the renderer knows about one pair (float colour, before any camera model)."""
    left: Optional[np.ndarray]     # float32 H x W x 3 BGR (None when rendered for disparity only)
    right: Optional[np.ndarray]    # float32 H x W x 3 BGR
    disp: np.ndarray               # float32 H x W, left-view disparity of every pixel (no NaN)
    out_of_frame: np.ndarray       # bool H x W: the match x - d lies left of the right image
    occluded: Optional[np.ndarray]  # bool H x W: hidden in the right view (None if not computed)


def out_of_frame(disp_left: np.ndarray) -> np.ndarray:
    """The match x - d of a left pixel lies left of the first right pixel centre (x - d < 0)."""
    xs = np.arange(disp_left.shape[1], dtype=np.float32)[None, :]
    return (xs - disp_left) < 0


_TEXTURE_MARGIN = 2  # raster pixels around what is seen: bilinear taps stay inside


def _seen_window(layer_index, views):
    """(p0, q0, rows, cols): raster rectangle of layer ``layer_index`` seen in any view."""
    lows, highs = [], []
    for owner, samples in views:
        sample = samples[layer_index]
        if sample is None:
            continue
        (x0, x1, y0, y1), p, q = sample
        mine = owner[y0:y1, x0:x1] == layer_index
        if mine.any():
            seen_p, seen_q = p[mine], q[mine]
            lows.append((seen_p.min(), seen_q.min()))
            highs.append((seen_p.max(), seen_q.max()))
    p0, q0 = (int(np.floor(v)) - _TEXTURE_MARGIN for v in np.min(lows, axis=0))
    p1, q1 = (int(np.ceil(v)) + _TEXTURE_MARGIN for v in np.max(highs, axis=0))
    return p0, q0, q1 - q0 + 1, p1 - p0 + 1


def render_stereo(layers, height: int, width: int, texture_fn=None,
                  with_colour: bool = True, with_occlusion: bool = False) -> StereoRender:
    """Render both views.

    Textures are the costly part, so they are made after both z-buffers are known, only for
    layers seen in at least one view and only over the raster rectangle that is seen:
    ``texture_fn(k, rows, cols)`` -> float32 rows x cols x 3 raster, placed at that
    rectangle's corner (``texture_origin``). Layers that already have a texture keep it.
    A texture is a fixed raster sampled identically by both views, so the right view stays
    exact whatever rectangle it covers.
    """
    disp, owner_left, samples_left = _geometry_pass(layers, height, width, "left")
    occluded = occluded_in_right(layers, disp) if with_occlusion else None
    if not with_colour:
        return StereoRender(None, None, disp, out_of_frame(disp), occluded)
    _, owner_right, samples_right = _geometry_pass(layers, height, width, "right")
    views = ((owner_left, samples_left), (owner_right, samples_right))
    for k in np.union1d(np.unique(owner_left), np.unique(owner_right)):
        layer = layers[k]
        if layer.texture is None:
            if texture_fn is None:
                raise ValueError(f"layer {k} is visible but has no texture and no texture_fn")
            p0, q0, rows, cols = _seen_window(k, views)
            layer.texture = texture_fn(int(k), rows, cols)
            layer.texture_origin = (p0, q0)
    left = _paint(layers, owner_left, samples_left)
    right = _paint(layers, owner_right, samples_right)
    return StereoRender(left, right, disp, out_of_frame(disp), occluded)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Round and clip a float image to uint8 0..255."""
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
