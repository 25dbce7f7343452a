"""Shared pieces of the procedural scene samplers (synthetic and phone domains)."""
import numpy as np

from .render import plane_layer

# Margin, in pixels, around the region an unbounded plane must cover (its raster origin
# and the extent over which its disparity is kept within bounds).
PLANE_MARGIN = 4


def plane_slope(rng: np.random.Generator, centre: float, radius: float, low: float,
                high: float, max_slope: float):
    """Random gradient (b, c) for a plane with value ``centre`` at its centre whose values on a
    disc of ``radius`` stay within [low, high]; |gradient| <= max_slope."""
    room = max(min(centre - low, high - centre), 0.0) / max(radius, 1e-6)
    magnitude = rng.uniform(0.0, min(max_slope, room))
    direction = rng.uniform(0.0, 2 * np.pi)
    return magnitude * np.cos(direction), magnitude * np.sin(direction)


def unbounded_plane(rng, height, width, max_disparity, centre, low, high, max_slope,
                    cx=None, cy=None):
    """An unbounded plane (layer without texture) whose disparity stays in [low, high] over
    the region the views can see: x from -margin to width + max_disparity + margin (the right
    view sees up to max_disparity beyond the left frame), y from -margin to height + margin."""
    x_origin = y_origin = -PLANE_MARGIN
    cols = int(np.ceil(width + max_disparity)) + 2 * PLANE_MARGIN
    rows = height + 2 * PLANE_MARGIN
    cx = x_origin + cols / 2.0 if cx is None else cx
    cy = y_origin + rows / 2.0 if cy is None else cy
    half_diagonal = float(np.hypot(cols, rows))  # generous: (cx, cy) may sit off-centre
    b, c = plane_slope(rng, centre, half_diagonal, low, high, max_slope)
    return plane_layer(centre, b, c, cx, cy, x_origin, y_origin)
