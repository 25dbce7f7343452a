"""Anti-aliased shape masks for procedural scenes, in an object's own raster coordinates.

Each function returns a float32 ``size x size`` raster in 0..1 whose shape lies inside the
circle of radius ``radius`` around the raster centre ``((size - 1) / 2, (size - 1) / 2)``.
The renderer samples it bilinearly and keeps samples >= 0.5, so an object's outline is the
0.5 level set of a continuous function of object coordinates: both views see exactly the same
outline, at sub-pixel precision.
"""
import cv2
import numpy as np

_SHIFT = 4  # cv2 drawing with 4 fractional bits: vertices at 1/16 px
_ONE = 1 << _SHIFT


def _canvas(size: int, radius: float):
    if radius <= 1.5 or size < 2 * radius:
        raise ValueError(f"shape radius {radius} must be > 1.5 and fit a {size}x{size} raster")
    return np.zeros((size, size), dtype=np.uint8), (size - 1) / 2.0


def _fill_polygon(canvas: np.ndarray, points: np.ndarray) -> np.ndarray:
    fixed = np.round(points * _ONE).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(canvas, [fixed], 255, lineType=cv2.LINE_AA, shift=_SHIFT)
    return canvas.astype(np.float32) / 255.0


def _radial_polygon(centre: float, angles: np.ndarray, radii: np.ndarray) -> np.ndarray:
    return np.stack([centre + radii * np.cos(angles), centre + radii * np.sin(angles)], axis=1)


def polygon_mask(rng: np.random.Generator, size: int, radius: float) -> np.ndarray:
    """Star-shaped polygon with 3..8 vertices at radii 0.45..1 of ``radius``."""
    canvas, centre = _canvas(size, radius)
    count = int(rng.integers(3, 9))
    # jittered equal spacing keeps the polygon simple (no self-intersection) but irregular
    angles = (np.arange(count) + rng.uniform(-0.35, 0.35, count)) * (2 * np.pi / count)
    angles += rng.uniform(0, 2 * np.pi)
    radii = (radius - 1.0) * rng.uniform(0.45, 1.0, count)
    return _fill_polygon(canvas, _radial_polygon(centre, angles, radii))


def ellipse_mask(rng: np.random.Generator, size: int, radius: float,
                 min_axis: float = 0.35) -> np.ndarray:
    """Ellipse with semi-axes in ``min_axis..1`` of ``radius`` (the renderer rotates it)."""
    canvas, centre = _canvas(size, radius)
    axes = (radius - 1.0) * rng.uniform(min_axis, 1.0, 2)
    cv2.ellipse(canvas, (int(round(centre * _ONE)), int(round(centre * _ONE))),
                (int(round(axes[0] * _ONE)), int(round(axes[1] * _ONE))), 0.0, 0.0, 360.0,
                255, thickness=-1, lineType=cv2.LINE_AA, shift=_SHIFT)
    return canvas.astype(np.float32) / 255.0


def blob_mask(rng: np.random.Generator, size: int, radius: float,
              harmonics: int = 4, wobble: float = 0.35) -> np.ndarray:
    """Smooth blob: radius(phi) = R (1 - wobble (1 + f(phi)) / 2), f a random sum of
    ``harmonics`` low angular harmonics normalised to -1..1."""
    canvas, centre = _canvas(size, radius)
    phi = np.linspace(0.0, 2 * np.pi, 96, endpoint=False)
    orders = np.arange(1, harmonics + 1)
    weights = rng.normal(size=harmonics) / orders
    phases = rng.uniform(0, 2 * np.pi, harmonics)
    f = (weights[:, None] * np.cos(orders[:, None] * phi[None] + phases[:, None])).sum(0)
    f = f / max(np.abs(f).max(), 1e-6)
    radii = (radius - 1.0) * (1.0 - wobble * (1.0 + f) / 2.0)
    return _fill_polygon(canvas, _radial_polygon(centre, phi, radii))


def rounded_rect_mask(rng: np.random.Generator, size: int, radius: float) -> np.ndarray:
    """Rectangle with rounded corners (boxes, screens, books, frames), from its signed distance."""
    _, centre = _canvas(size, radius)
    # half sides a, b with a^2 + b^2 <= (R - 1)^2 so the corners stay inside the circle
    angle = rng.uniform(0.25, 1.3)
    half = (radius - 1.5) * np.array([np.cos(angle), np.sin(angle)])
    corner = rng.uniform(0.1, 0.5) * half.min()
    grid = np.arange(size, dtype=np.float32) - centre
    qx = np.abs(grid)[None, :] - (half[0] - corner)
    qy = np.abs(grid)[:, None] - (half[1] - corner)
    outside = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0))
    inside = np.minimum(np.maximum(qx, qy), 0)
    signed_distance = outside + inside - corner
    return np.clip(0.5 - signed_distance, 0.0, 1.0).astype(np.float32)


def _segment_distance(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from the points (px, py) to the segment a-b."""
    ab = b - a
    t = ((px - a[0]) * ab[0] + (py - a[1]) * ab[1]) / max(float(ab @ ab), 1e-9)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(px - (a[0] + t * ab[0]), py - (a[1] + t * ab[1]))


def thin_mask(rng: np.random.Generator, size: int, radius: float, thickness: float,
              bends: int = 0) -> np.ndarray:
    """A thin structure across the raster: a polyline of ``bends + 1`` segments (a pole, rod,
    cable or branch) of width ``thickness`` px whose ends lie near the circle of ``radius``.

    The mask is clip(thickness / 2 - distance + 0.5, 0, 1), an anti-aliased stroke whose 0.5
    level set is exactly the stroke's outline, as the other masks here.
    """
    _, centre = _canvas(size, radius)
    if not 0.5 <= thickness < radius:
        raise ValueError(f"thin structure thickness {thickness} must be in [0.5, radius)")
    reach = radius - thickness / 2 - 1.0
    angle = rng.uniform(0, np.pi)
    ends = np.array([[np.cos(angle), np.sin(angle)], [-np.cos(angle), -np.sin(angle)]])
    ends *= reach * rng.uniform(0.6, 1.0, (2, 1))
    points = [ends[0]]
    for k in range(1, bends + 1):
        # interior vertices pushed sideways: a bent wire or a branching twig
        along = ends[0] + (ends[1] - ends[0]) * k / (bends + 1)
        normal = np.array([-np.sin(angle), np.cos(angle)])
        points.append(along + normal * rng.uniform(-0.35, 0.35) * reach)
    points.append(ends[1])
    points = np.array(points)
    norms = np.maximum(np.linalg.norm(points, axis=1, keepdims=True) / reach, 1.0)
    points = points / norms + centre  # every vertex inside the circle: the stroke stays inside
    grid = np.arange(size, dtype=np.float32)
    px, py = grid[None, :], grid[:, None]
    distance = np.full((size, size), np.inf, dtype=np.float32)
    for a, b in zip(points[:-1], points[1:]):
        distance = np.minimum(distance, _segment_distance(px, py, a, b))
    return np.clip(thickness / 2 - distance + 0.5, 0.0, 1.0).astype(np.float32)
