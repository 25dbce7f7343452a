"""What close-range daily scenes show that the source domain covers only rarely: thin structures
and fine detail, for ``zole.data.phone``.

Masks (for :func:`zole.data.render.object_layer`, square float32 rasters in 0..1, inside where
>= 0.5): stroked polylines (stems, cables, wires, pens), filled leaf outlines and tufts of strands
(hair, brushes, grass), drawn on a 4x supersampled canvas and area-averaged, so a stroke's 0.5
level set is its outline at a quarter-pixel precision whatever its sub-pixel width.

Textures (float32 rows x cols x 3 BGR, about 0..255, functions of raster coordinates as in
``zole.data.textures``): text-like print, fine fabric, fine grain, leaves, plain plastic or
metal (cables, pens) and hair, at the scales a phone sees at arm's length (periods and cells of
1.5..4 px at 320 px width), beside the indoor families of :func:`textures.phone_texture`.

Every scale here is given at ``REFERENCE_WIDTH`` = 320 px (the CPU default) and scaled with the
image width by the caller (``texture_at_scale``), so a pair at 768 px shows the same scene as
one at 320, not a different one; strokes never get narrower than ``MIN_STROKE`` px, below which
a point-sampled renderer aliases them (a real camera integrates over the pixel instead).
"""
import cv2
import numpy as np

from .textures import fractal_noise, phone_texture, shading, value_noise

REFERENCE_WIDTH = 320
MIN_STROKE = 1.5   # px; the renderer point-samples, as _MIN_EDGE in zole.data.textures
# px: a Gaussian of 0.4 px keeps 70% of a 3 px period's contrast and 45% at 2 px (the
# sampling limit), and takes the aliasing harmonics of sharp texture detail down with it
TEXTURE_PREFILTER = 0.4
_SUPERSAMPLE = 4
_SHIFT = 4         # cv2 drawing with 4 fractional bits


# ----------------------------------------------------------------------------------- masks

class StrokeCanvas:
    """A square mask raster of ``size`` px drawn at 4x and area-averaged (anti-aliased)."""

    def __init__(self, size: int):
        self.size = int(size)
        self._canvas = np.zeros((self.size * _SUPERSAMPLE,) * 2, dtype=np.uint8)

    @staticmethod
    def _fixed(points: np.ndarray) -> np.ndarray:
        # raster pixel p covers supersampled pixels 4p .. 4p + 3: p -> 4 (p + 0.5) - 0.5
        fine = (np.asarray(points, dtype=np.float64) + 0.5) * _SUPERSAMPLE - 0.5
        return np.round(fine * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    def stroke(self, points: np.ndarray, width: float):
        """A polyline (N x 2 raster points) of ``width`` px with round caps."""
        thickness = max(int(round(width * _SUPERSAMPLE)), 1)
        cv2.polylines(self._canvas, [self._fixed(points)], False, 255, thickness=thickness,
                      lineType=cv2.LINE_8, shift=_SHIFT)

    def fill(self, polygon: np.ndarray):
        cv2.fillPoly(self._canvas, [self._fixed(polygon)], 255, lineType=cv2.LINE_8,
                     shift=_SHIFT)

    def mask(self) -> np.ndarray:
        coarse = cv2.resize(self._canvas, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return coarse.astype(np.float32) / np.float32(255.0)


def smooth_curve(rng, start, heading, length, bend, wiggle, count=24):
    """Points of a curve from ``start`` (x, y) leaving at ``heading`` (rad): its direction turns
    at the constant rate ``bend`` (rad per unit length) plus a smooth random ``wiggle`` (rad),
    a stem, a strand or a lying cable."""
    s = np.linspace(0.0, 1.0, count)
    phases = rng.uniform(0, 2 * np.pi, 2)
    turn = wiggle * (np.sin(2 * np.pi * s + phases[0]) + 0.5 * np.sin(4 * np.pi * s + phases[1]))
    angle = heading + bend * length * s + turn
    step = length / (count - 1)
    dx, dy = np.cos(angle) * step, np.sin(angle) * step
    xs = start[0] + np.concatenate([[0.0], np.cumsum(dx[:-1])])
    ys = start[1] + np.concatenate([[0.0], np.cumsum(dy[:-1])])
    return np.stack([xs, ys], axis=1)


def sagging_curve(rng, start, end, sag, count=24):
    """A cable hung between two points: a parabola (a shallow catenary) sagging by ``sag`` px
    below the chord, plus a slight random sideways wave."""
    s = np.linspace(0.0, 1.0, count)[:, None]
    start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    chord = end - start
    points = start + s * chord
    points[:, 1:] += 4.0 * sag * s * (1.0 - s)
    normal = np.array([-chord[1], chord[0]]) / max(np.linalg.norm(chord), 1e-6)
    wave = rng.uniform(-0.03, 0.03) * np.linalg.norm(chord) * np.sin(np.pi * s * rng.integers(1, 4))
    return points + wave * normal


def leaf_outline(base, angle, length, width, count=16):
    """A pointed leaf (lanceolate to ovate) from ``base`` along ``angle``: half-width
    width / 2 sin(pi t)^0.7 at t of its length, as a closed polygon."""
    t = np.linspace(0.0, 1.0, count)
    half = 0.5 * width * np.sin(np.pi * t) ** 0.7
    along = np.array([np.cos(angle), np.sin(angle)])
    across = np.array([-along[1], along[0]])
    side_a = base + (t * length)[:, None] * along + half[:, None] * across
    side_b = base + (t * length)[:, None] * along - half[:, None] * across
    return np.concatenate([side_a, side_b[::-1][1:-1]])


def plant_stems(rng, base, size, stroke):
    """Stems rising from ``base`` (x, y), with leaves along them, of a plant about ``size`` px
    tall: one list of parts per stem, ("stroke", points, width) and ("fill", polygon)."""
    stems = []
    for _ in range(int(rng.integers(3, 9))):
        heading = -np.pi / 2 + rng.uniform(-0.9, 0.9)
        length = size * rng.uniform(0.4, 1.0)
        stem = smooth_curve(rng, base, heading, length, rng.uniform(-1.5, 1.5) / length,
                            rng.uniform(0.0, 0.15))
        parts = [("stroke", stem, stroke * rng.uniform(1.0, 1.6))]
        for t in np.sort(rng.uniform(0.3, 1.0, int(rng.integers(1, 6)))):
            at = stem[min(int(t * (len(stem) - 1)), len(stem) - 2)]
            side = rng.choice((-1.0, 1.0))
            leaf_length = size * rng.uniform(0.12, 0.35)
            parts.append(("fill", leaf_outline(at, heading + side * rng.uniform(0.4, 1.2),
                                               leaf_length, leaf_length * rng.uniform(0.25, 0.6))))
        stems.append(parts)
    return stems


def tuft_parts(rng, root, length, stroke):
    """Hair-like strands (hair, a brush, fur, grass): 12..40 thin curves from around ``root``
    fanning out about a common direction."""
    direction = rng.uniform(0, 2 * np.pi)
    spread = rng.uniform(0.2, 0.7)
    parts = []
    for _ in range(int(rng.integers(12, 41))):
        start = np.asarray(root) + rng.normal(0.0, 0.06 * length, 2)
        strand = length * rng.uniform(0.5, 1.0)
        curve = smooth_curve(rng, start, direction + rng.uniform(-spread, spread), strand,
                             rng.uniform(-2.0, 2.0) / strand, rng.uniform(0.0, 0.1))
        parts.append(("stroke", curve, stroke * rng.uniform(1.0, 1.3)))
    return parts


def parts_extent(parts):
    """(centre x, centre y, radius) of a disc that holds every part (strokes with their width)."""
    points = np.concatenate([p[1] for p in parts])
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2.0
    widest = max([p[2] for p in parts if p[0] == "stroke"], default=0.0)
    radius = float(np.linalg.norm(points - centre, axis=1).max()) + widest / 2 + 1.5
    return float(centre[0]), float(centre[1]), radius


def parts_mask(parts, centre_x, centre_y, radius) -> np.ndarray:
    """Square raster (2 ceil(radius) + 3 px) of ``parts`` given in image coordinates, its centre
    at image point (centre_x, centre_y), for ``object_layer(..., angle=0, ...)``."""
    size = 2 * int(np.ceil(radius)) + 3
    offset = np.array([(size - 1) / 2.0 - centre_x, (size - 1) / 2.0 - centre_y])
    canvas = StrokeCanvas(size)
    for part in parts:
        if part[0] == "stroke":
            canvas.stroke(part[1] + offset, part[2])
        else:
            canvas.fill(part[1] + offset)
    return canvas.mask()


# -------------------------------------------------------------------------------- textures

def _muted(rng, low=40.0, high=220.0, chroma=18.0):
    """A natural colour: a grey level plus a small chroma (BGR)."""
    return (rng.uniform(low, high) + rng.normal(0, chroma, 3)).astype(np.float32)


def _rotated(rng, rows, cols):
    xs = np.arange(cols, dtype=np.float32)[None, :]
    ys = np.arange(rows, dtype=np.float32)[:, None]
    theta = rng.uniform(0, np.pi)
    cos, sin = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    return xs * cos + ys * sin, -xs * sin + ys * cos


def _mix(c0, c1, weight):
    return c0 + (c1 - c0) * weight[:, :, None]


def print_texture(rng, rows, cols):
    """Text-like print (pages, labels, packaging): lines of glyph marks on paper. A glyph cell is
    1.5..4 px (an x-height of a few px: body text at arm's length); marks are thresholded
    lattice noise at the cell scale, with a soft threshold so an edge spans >= ~1 px."""
    u, v = _rotated(rng, rows, cols)
    cell = rng.uniform(1.5, 4.0)
    pitch = np.float32(cell * rng.uniform(2.2, 3.5))     # line spacing
    x_height = np.float32(cell * rng.uniform(1.2, 2.0))
    phase = np.mod(v, pitch)
    in_line = np.clip(np.minimum(phase, x_height - phase) + 0.5, 0.0, 1.0)
    # words: gaps where a coarse noise along the line is low
    words = np.clip(4.0 * (value_noise(rng, rows, cols, cell * rng.uniform(4, 8))[:, :, 0] - 0.3),
                    0.0, 1.0)
    marks = value_noise(rng, rows, cols, cell)[:, :, 0]
    gain = np.float32(np.clip(cell, 1.2, 3.0))
    ink = np.clip(0.5 + gain * (marks - 0.5) * 2.0, 0.0, 1.0) * in_line * words
    paper = _muted(rng, 185, 245, 8)
    colour = _muted(rng, 15, 90, 30) if rng.random() < 0.8 else _muted(rng, 40, 160, 60)
    return _mix(paper, colour, ink.astype(np.float32))


def fine_fabric_texture(rng, rows, cols):
    """Fine woven fabric (shirts, cushions, tablecloths): two thread gratings of period 2.5..4 px
    (sinusoidal, so nothing above half the sampling rate) with slub irregularity."""
    u, v = _rotated(rng, rows, cols)
    period_u, period_v = rng.uniform(2.5, 4.0, 2).astype(np.float32)
    slub = value_noise(rng, rows, cols, rng.uniform(4, 10), 2)
    warp = np.cos(u * np.float32(2 * np.pi) / period_u) * (0.6 + 0.8 * slub[:, :, 0])
    weft = np.cos(v * np.float32(2 * np.pi) / period_v) * (0.6 + 0.8 * slub[:, :, 1])
    weight = np.clip(0.5 + 0.25 * (warp + rng.uniform(0.5, 1.0) * weft), 0.0, 1.0)
    return _mix(_muted(rng, 30, 130), _muted(rng, 110, 230), weight.astype(np.float32))


def fine_grain_texture(rng, rows, cols):
    """Fine grain (carpet, cork, felt, concrete, painted plaster): noise cells of 1.5..4 px."""
    noise = fractal_noise(rng, rows, cols, rng.uniform(1.5, 4.0), 2, 0.6, 3)
    luma = noise.mean(axis=2) - 0.5
    return (_muted(rng)[None, None, :] + rng.uniform(40, 110) * luma[:, :, None]
            + 12.0 * (noise - 0.5)).astype(np.float32)


def leaf_texture(rng, rows, cols):
    """Leaves and stems: greens with parallel veins (period 5..15 px) and a fine grain."""
    u, _ = _rotated(rng, rows, cols)
    green = np.array([rng.uniform(20, 90), rng.uniform(80, 180), rng.uniform(30, 130)],
                     dtype=np.float32)
    veins = 0.5 + 0.5 * np.cos(u * np.float32(2 * np.pi / rng.uniform(5, 15)))
    blotch = fractal_noise(rng, rows, cols, rng.uniform(10, 40), 3, 0.5)[:, :, 0] - 0.5
    grain = value_noise(rng, rows, cols, rng.uniform(1.5, 3.0))[:, :, 0] - 0.5
    light = 1.0 + 0.15 * veins + 0.4 * blotch + 0.25 * grain
    return (green[None, None, :] * light[:, :, None]).astype(np.float32)


def plain_texture(rng, rows, cols):
    """Plastic, painted metal, rubber (cables, pens, handles): one colour from a palette, faint
    grain. Thin and nearly textureless: only their outlines can be matched."""
    palette = (_muted(rng, 10, 50, 5), _muted(rng, 200, 245, 5), _muted(rng, 60, 180, 10),
               np.array([rng.uniform(20, 80), rng.uniform(20, 80), rng.uniform(120, 220)]),
               np.array([rng.uniform(120, 220), rng.uniform(40, 120), rng.uniform(20, 80)]))
    colour = np.asarray(palette[int(rng.integers(len(palette)))], dtype=np.float32)
    grain = value_noise(rng, rows, cols, rng.uniform(2.0, 6.0))[:, :, 0] - 0.5
    return (colour[None, None, :] + rng.uniform(3, 12) * grain[:, :, None]).astype(np.float32)


def hair_texture(rng, rows, cols):
    """Hair and fur: dark to blond, fine streaky noise along one direction."""
    u, v = _rotated(rng, rows, cols)
    base = _muted(rng, 20, 160, 10) * np.array([0.8, 0.95, 1.1], dtype=np.float32)
    streak = np.sin(u * np.float32(2 * np.pi / rng.uniform(3.0, 6.0))
                    + 3.0 * value_noise(rng, rows, cols, rng.uniform(6, 20))[:, :, 0])
    return (base[None, None, :] * (1.0 + 0.15 * streak)[:, :, None]).astype(np.float32)


# material name -> texture function (rng, rows, cols); "indoor" is textures.phone_texture's
# families (wood, marble, bricks / tiles, dots, coarse weave, smooth walls)
MATERIALS = {
    "indoor": phone_texture,
    "print": print_texture,
    "fabric": fine_fabric_texture,
    "grain": fine_grain_texture,
    "leaf": leaf_texture,
    "plain": plain_texture,
    "hair": hair_texture,
}
_SHADED = ("print", "fabric", "grain", "leaf", "plain", "hair")  # indoor shades itself


def material_texture(material: str, rng, rows: int, cols: int) -> np.ndarray:
    """Texture of ``material`` at the reference scale (rows x cols raster px)."""
    texture = MATERIALS[material](rng, rows, cols)
    if material in _SHADED:
        texture = texture * shading(rng, rows, cols, rng.uniform(0.05, 0.3))
    return texture.astype(np.float32)


def texture_at_scale(material: str, rng, rows: int, cols: int, scale: float) -> np.ndarray:
    """Texture for a raster of rows x cols px at ``scale`` = width / REFERENCE_WIDTH: made at the
    reference scale and resized (area-averaged when shrinking), so the pattern's size in the image
    is the same fraction of the width at any image size; then prefiltered by a Gaussian of
    ``TEXTURE_PREFILTER`` px, as a renderer mip-maps: the views point-sample the surface, and
    detail above half the sampling rate (the cusps of the indoor weave and marble veins) would
    alias differently in the two views at sub-pixel disparity, where a camera's pixels
    integrate it away."""
    if abs(scale - 1.0) < 1e-6:
        texture = material_texture(material, rng, rows, cols)
    else:
        small_rows = int(np.ceil(rows / scale)) + 2
        small_cols = int(np.ceil(cols / scale)) + 2
        small = material_texture(material, rng, small_rows, small_cols)
        size = (max(int(round(small_cols * scale)), cols),
                max(int(round(small_rows * scale)), rows))
        interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        texture = np.ascontiguousarray(cv2.resize(small, size, interpolation=interpolation)
                                       [:rows, :cols])
    return cv2.GaussianBlur(texture, (0, 0), TEXTURE_PREFILTER, borderType=cv2.BORDER_REFLECT_101)
