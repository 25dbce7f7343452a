"""Procedural textures as functions of an object's own raster coordinates.

A texture is a float32 ``height x width x 3`` BGR raster (values about 0..255) generated
once per surface, over the part of its raster that the views see. The renderer samples it
bilinearly at continuous object coordinates, so a surface point gets the same colour in the
left and the right view, at any sub-pixel disparity. Two families, one per domain, so that the target domain really differs from the
source domain:

* :func:`synthetic_texture` (FlyingThings3D stand-in): a rich bank at many scales and
  contrasts: 1/f natural-image statistics, multi-scale value noise, stripes, checkers and
  periodic lattices, gradients, fine grain and smooth low-texture surfaces; saturated colours
  and strong shading.
* :func:`phone_texture` (smartphone stand-in): muted colours, wood grain, marble, bricks or
  tiles, polka dots, woven fabric and smooth low-contrast colour fields (hard to match, as
  walls and skin are), fine grain and soft shading.
"""
import cv2
import numpy as np

_MIN_CELL = 1.5  # finest noise cell, in raster pixels; finer would alias in both views alike
# Narrowest edge of a periodic pattern, px: a pattern edge is a smooth step at least this wide.
# Images are point samples of the texture; steps narrower than ~1.5 px alias, and bilinear
# interpolation of the right view (what a matcher does at sub-pixel disparity) then no longer
# reproduces the left view, much as a real camera's pixel-area integration prevents.
_MIN_EDGE = 1.5
# Lattices coarser than this are interpolated bicubically (bilinear shows its diamond grid at
# coarse scales); finer ones bilinearly, which looks the same there and is 6x faster.
_CUBIC_FROM_CELL = 8.0


def _grid(height: int, width: int):
    return (np.arange(width, dtype=np.float32)[None, :],
            np.arange(height, dtype=np.float32)[:, None])


def _rotated(rng: np.random.Generator, height: int, width: int):
    """Coordinates (u, v) rotated by a random angle: patterns get random orientations."""
    xs, ys = _grid(height, width)
    theta = rng.uniform(0, np.pi)
    cos, sin = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    return xs * cos + ys * sin, -xs * sin + ys * cos


def _mix(colour0: np.ndarray, colour1: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """colour0 + (colour1 - colour0) * weight, weight H x W in 0..1 -> H x W x 3."""
    c0 = colour0.astype(np.float32)
    c1 = colour1.astype(np.float32)
    return c0 + (c1 - c0) * weight[:, :, None]


def value_noise(rng: np.random.Generator, height: int, width: int, cell: float,
                channels: int = 1) -> np.ndarray:
    """Smooth noise in 0..1 (about), H x W x channels: random values on a lattice of spacing
    ``cell`` raster pixels, interpolated (bicubic for coarse cells), random lattice offset."""
    cell = max(float(cell), _MIN_CELL)
    rows = int(np.ceil(height / cell)) + 3
    cols = int(np.ceil(width / cell)) + 3
    lattice = rng.random((rows, cols, channels), dtype=np.float32)
    full = (int(np.ceil(cols * cell)), int(np.ceil(rows * cell)))
    if cell >= _CUBIC_FROM_CELL:
        # bicubic to ~4 px per lattice cell, then bilinear: the same smooth field at a
        # fraction of the cost of a full-resolution bicubic resize
        step = int(cell // 4)
        coarse = (int(np.ceil(full[0] / step)), int(np.ceil(full[1] / step)))
        out = cv2.resize(lattice, coarse, interpolation=cv2.INTER_CUBIC)
        out = cv2.resize(out, full, interpolation=cv2.INTER_LINEAR)
    else:
        out = cv2.resize(lattice, full, interpolation=cv2.INTER_LINEAR)
    out = out.reshape(out.shape[0], out.shape[1], channels)
    oy, ox = rng.integers(0, int(cell) + 1, 2)
    return out[oy:oy + height, ox:ox + width]


def fractal_noise(rng: np.random.Generator, height: int, width: int, cell: float,
                  octaves: int = 4, persistence: float = 0.5, channels: int = 1) -> np.ndarray:
    """Sum of ``octaves`` value noises with cells cell, cell/2, ... and amplitudes 1, p, p^2, ...,
    normalised to about 0..1 (multi-scale structure: coarse blobs carrying fine detail)."""
    total = np.zeros((height, width, channels), dtype=np.float32)
    weight = 0.0
    amplitude = 1.0
    for _ in range(octaves):
        if cell < _MIN_CELL:
            break
        total += amplitude * value_noise(rng, height, width, cell, channels)
        weight += amplitude
        amplitude *= persistence
        cell /= 2.0
    return total / max(weight, 1e-6)


def _stretch(noise: np.ndarray) -> np.ndarray:
    """Stretch a noise field to span 0..1 (fractal sums concentrate around 0.5)."""
    low, high = noise.min(), noise.max()
    return (noise - low) / max(high - low, 1e-6)


def shading(rng: np.random.Generator, height: int, width: int, strength: float) -> np.ndarray:
    """Multiplicative Lambertian-like shading H x W x 1: a linear ramp (a tilted light) plus
    a soft radial highlight, mean about 1, varying by about +-strength."""
    # smooth at the scale of the raster: evaluate on an 8x coarser grid, interpolate bilinearly
    rows, cols = max(height // 8, 1) + 2, max(width // 8, 1) + 2
    u = np.linspace(-0.5, 0.5, cols, dtype=np.float32)[None, :]
    v = np.linspace(-0.5, 0.5, rows, dtype=np.float32)[:, None]
    direction = rng.normal(size=2)
    direction /= max(np.linalg.norm(direction), 1e-6)
    ramp = direction[0] * u + direction[1] * v
    centre = rng.uniform(-0.3, 0.3, 2)
    highlight = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / 0.08) - 0.5
    coarse = np.maximum(1.0 + strength * (ramp + 0.5 * highlight), 0.1).astype(np.float32)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)[:, :, None]


# ----------------------------------------------------------------------------- source domain

def _vivid(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 255, 3)


def pink_noise(rng: np.random.Generator, height: int, width: int, exponent: float,
               channels: int = 1) -> np.ndarray:
    """Gaussian noise with a 1/f^exponent amplitude spectrum, H x W x channels, stretched to
    about 0..1 (1st..99th percentile). Natural images have amplitude spectra close to 1/f
    (exponent ~1, power 1/f^2; Field 1987); 0.6..1.4 spans grainy to smooth scenes."""
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.rfftfreq(width)[None, :]
    radius = np.hypot(fx, fy)
    radius[0, 0] = 1.0
    amplitude = radius ** -float(exponent)
    amplitude[0, 0] = 0.0
    out = np.empty((height, width, channels), dtype=np.float32)
    for k in range(channels):
        spectrum = amplitude * (rng.standard_normal(amplitude.shape)
                                + 1j * rng.standard_normal(amplitude.shape))
        field = np.fft.irfft2(spectrum, s=(height, width))
        low, high = np.percentile(field, (1, 99))
        out[:, :, k] = (field - low) / max(high - low, 1e-9)
    return out


def _natural(rng, height, width):
    """1/f statistics, colour correlated across channels as in photographs."""
    luma = pink_noise(rng, height, width, rng.uniform(0.6, 1.4))
    chroma = pink_noise(rng, height, width, rng.uniform(0.9, 1.6), 3) - 0.5
    return _mix(_vivid(rng), _vivid(rng), luma[:, :, 0]) + rng.uniform(20, 80) * chroma


def _value_noise_colour(rng, height, width):
    noise = _stretch(fractal_noise(rng, height, width, rng.uniform(6, 48), 5, 0.55, 3))
    low, high = _vivid(rng), _vivid(rng)
    return low.astype(np.float32) + (high - low).astype(np.float32) * noise


def _stripes(rng, height, width):
    u, _ = _rotated(rng, height, width)
    period = rng.uniform(3, 40)
    # tanh(sharp sin(2 pi u / period)) reaches +-tanh(1) within period / (2 pi sharp) px
    sharp = min(rng.uniform(1, 8), period / (2 * np.pi * _MIN_EDGE))
    wave = np.sin(u * np.float32(2 * np.pi / period) + np.float32(rng.uniform(0, 2 * np.pi)))
    return _mix(_vivid(rng), _vivid(rng), 0.5 + 0.5 * np.tanh(sharp * wave) / np.tanh(sharp))


def _checkers(rng, height, width):
    u, v = _rotated(rng, height, width)
    period = np.float32(rng.uniform(4, 40))
    product = np.sin(u * np.float32(np.pi) / period) * np.sin(v * np.float32(np.pi) / period)
    sharp = min(6.0, float(period) / (np.pi * _MIN_EDGE))
    return _mix(_vivid(rng), _vivid(rng), 0.5 + 0.5 * np.tanh(sharp * product))


def _lattice(rng, height, width):
    """Periodic 2-D patterns: dots, grids, weaves (sums of two gratings)."""
    u, v = _rotated(rng, height, width)
    period_u, period_v = rng.uniform(3, 24, 2).astype(np.float32)
    wave = (np.cos(u * np.float32(2 * np.pi) / period_u)
            + rng.uniform(0.3, 1.0) * np.cos(v * np.float32(2 * np.pi) / period_v))
    sharp = min(4.0, float(min(period_u, period_v)) / (2 * np.pi * _MIN_EDGE))
    return _mix(_vivid(rng), _vivid(rng), 0.5 + 0.5 * np.tanh(sharp * wave / 1.5))


def _gradient(rng, height, width):
    u, _ = _rotated(rng, height, width)
    ramp = (u - u.min()) / max(float(u.max() - u.min()), 1e-6)
    noise = fractal_noise(rng, height, width, rng.uniform(4, 24), 4, 0.5, 3) - 0.5
    return _mix(_vivid(rng), _vivid(rng), ramp) + rng.uniform(40, 120) * noise


def _grain(rng, height, width):
    """Fine grain only (sand, gravel, concrete at a distance): cells of 1.5..3 px."""
    noise = fractal_noise(rng, height, width, rng.uniform(1.5, 3.0), 2, 0.6, 3)
    return _mix(_vivid(rng), _vivid(rng), _stretch(noise.mean(axis=2))) + 30 * (noise - 0.5)


def _plain(rng, height, width):
    """Smooth, low-texture surfaces (painted walls, plastic): hard, as in FlyingThings3D."""
    noise = fractal_noise(rng, height, width, rng.uniform(40, 160), 3, 0.4, 3)
    return _vivid(rng).astype(np.float32) + rng.uniform(5, 30) * (noise - 0.5)


# (family, weight): a rich bank at many scales; plain surfaces are a minority, as in
# FlyingThings3D, where most objects carry photographic or procedural textures.
_SYNTHETIC_FAMILIES = ((_natural, 3), (_value_noise_colour, 2), (_stripes, 1.5),
                       (_checkers, 1), (_lattice, 1), (_gradient, 1), (_grain, 1), (_plain, 0.7))
_SYNTHETIC_WEIGHTS = np.array([w for _, w in _SYNTHETIC_FAMILIES]) / sum(
    w for _, w in _SYNTHETIC_FAMILIES)


def synthetic_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Texture of a FlyingThings3D-like object or background, float32 H x W x 3 (BGR): a family
    from the bank above, a random contrast (log-uniform 0.25..1.3 around the mean), fine
    luminance detail of random strength (none on plain surfaces) and shading."""
    index = int(rng.choice(len(_SYNTHETIC_FAMILIES), p=_SYNTHETIC_WEIGHTS))
    family = _SYNTHETIC_FAMILIES[index][0]
    base = family(rng, height, width)
    mean = base.reshape(-1, 3).mean(axis=0)
    contrast = np.float32(np.exp(rng.uniform(np.log(0.25), np.log(1.3))))
    base = mean + contrast * (base - mean)
    if family is not _plain:
        # fine luminance detail: what the correlation layer latches onto
        detail = fractal_noise(rng, height, width, rng.uniform(1.5, 6), 3, 0.6) - 0.5
        base = base + rng.uniform(5, 70) * detail
    return (base * shading(rng, height, width, rng.uniform(0.1, 0.6))).astype(np.float32)


# ----------------------------------------------------------------------------- target domain

def _muted(rng: np.random.Generator, low: float = 40, high: float = 220) -> np.ndarray:
    """Natural-looking colour: a grey level plus a small chroma (walls, wood, skin, cloth)."""
    return rng.uniform(low, high) + rng.normal(0, 18, 3)


def _wood(rng, height, width):
    u, v = _rotated(rng, height, width)
    turbulence = fractal_noise(rng, height, width, rng.uniform(20, 80), 4) * rng.uniform(5, 25)
    period = np.float32(rng.uniform(4, 14))
    rings = np.sin((u + turbulence[:, :, 0] + 0.02 * v * v / max(height, 1)) * (2 * np.pi / period))
    return _mix(_muted(rng, 60, 140), _muted(rng, 130, 220), (0.5 + 0.5 * rings) ** 1.5)


def _marble(rng, height, width):
    u, _ = _rotated(rng, height, width)
    veins = fractal_noise(rng, height, width, rng.uniform(30, 90), 5, 0.6)[:, :, 0]
    phase = u / np.float32(rng.uniform(30, 90)) + veins * np.float32(rng.uniform(2, 5))
    weight = np.abs(np.sin(phase * np.float32(np.pi))) ** 0.4
    return _mix(_muted(rng, 60, 120), _muted(rng, 170, 240), weight)


def _bricks(rng, height, width):
    xs, ys = _grid(height, width)
    brick_h = rng.uniform(8, 30)
    brick_w = brick_h * rng.uniform(1.5, 3.5)
    mortar = rng.uniform(1.0, 3.0)
    row = np.floor(ys / brick_h)
    x_shift = xs + (row % 2) * (brick_w / 2)
    col = np.floor(x_shift / brick_w)
    # distance to the nearest mortar line, smoothed over one pixel (sub-pixel edges)
    dx = np.minimum(x_shift - col * brick_w, (col + 1) * brick_w - x_shift)
    dy = np.minimum(ys - row * brick_h, (row + 1) * brick_h - ys)
    in_brick = np.clip(np.minimum(dx, dy) - mortar / 2 + 0.5, 0.0, 1.0)
    base_colour = _muted(rng, 70, 190)
    # bricks vary mostly in lightness, a little in hue
    table = base_colour + rng.normal(0, 14, (64, 1)) + rng.normal(0, 5, (64, 3))
    index = ((row * 7 + col * 13) % 64).astype(np.int64)
    bricks = table[index].astype(np.float32)
    mortar_colour = _muted(rng, 150, 230).astype(np.float32)
    return mortar_colour + (bricks - mortar_colour) * in_brick[:, :, None]


def _dots(rng, height, width):
    u, v = _rotated(rng, height, width)
    period = np.float32(rng.uniform(8, 28))
    radius = period * np.float32(rng.uniform(0.15, 0.4))
    row = np.floor(v / period)
    u_shift = u + (row % 2) * (period / 2)
    du = u_shift - (np.floor(u_shift / period) + 0.5) * period
    dv = v - (row + 0.5) * period
    weight = np.clip(radius - np.sqrt(du * du + dv * dv) + 0.5, 0.0, 1.0)
    return _mix(_muted(rng), _muted(rng), weight)


def _weave(rng, height, width):
    u, v = _rotated(rng, height, width)
    period = np.float32(rng.uniform(3, 10))
    across = np.abs(np.sin(u * np.float32(np.pi) / period))
    along = np.abs(np.sin(v * np.float32(np.pi) / period))
    over = (np.floor(u / period) + np.floor(v / period)) % 2
    weight = np.where(over > 0, across, along) ** 0.7
    return _mix(_muted(rng, 30, 120), _muted(rng, 100, 220), weight)


def _smooth(rng, height, width):
    noise = fractal_noise(rng, height, width, rng.uniform(60, 200), 3, 0.4, 3)
    return _muted(rng).astype(np.float32) + rng.uniform(15, 50) * (noise - 0.5)


_PHONE_FAMILIES = (_wood, _marble, _bricks, _dots, _weave, _smooth)


def phone_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Texture of a smartphone-scene surface, float32 H x W x 3 (BGR)."""
    family = _PHONE_FAMILIES[int(rng.integers(len(_PHONE_FAMILIES)))]
    base = family(rng, height, width)
    grain = fractal_noise(rng, height, width, rng.uniform(1.5, 3.0), 2, 0.5) - 0.5
    base = base + rng.uniform(4, 16) * grain
    return (base * shading(rng, height, width, rng.uniform(0.05, 0.3))).astype(np.float32)
