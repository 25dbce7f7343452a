"""``PhoneCamera``: the two rear cameras of a 2017-era dual-camera smartphone, as documented knobs.

The paper (Sec. 1, 3.1) names the causes of generalisation glitches on real pairs: noise,
photometric distortions and imperfect rectification. :meth:`PhoneCamera.apply` turns the ideal
render of a rectified pair (float BGR, 0..255, display-referred) into what the phone delivers,
stage by stage in the physical order of a capture (``docs/phone_domain.md`` gives every number's
source):

1. geometry: the right camera's residual rectification error, a vertical shift and a tiny
   rotation about the image centre (its true pose differs from the calibrated one);
2. lens, on linear light: optical blur (pixel aperture and lens, a Gaussian in px), defocus of a
   fixed-focus-distance lens (blur-disc diameter (A / B) |d - d_focus| px from the view's own
   disparity map, see :meth:`PhoneCamera.apply`), vignetting (a fraction of the natural
   cos^4 falloff that lens-shading correction leaves);
3. exposure: each camera's auto-exposure misses by its own fraction of a stop;
4. sensor: an RGGB Bayer colour filter keeps one channel per pixel, then shot and read noise
   (Poisson-Gaussian, variance a x + b^2 of the linear signal x, full scale 1; Foi et al.,
   IEEE TIP 2008), clipping at full scale and a 10-bit ADC;
5. ISP: white balance (each camera's AWB misses by its own per-channel factor), demosaicing
   (OpenCV), the tone curve (sRGB with a per-camera exponent), 8-bit output, JPEG.

The left view is the main (wide) camera, the right view the secondary one: smaller pixels and a
slower lens collect fewer electrons, so it runs at a higher gain (more shot and read noise), and
its cheaper optics blur and vignette more. Every random amount is drawn from the generator passed
to ``apply`` in a fixed order whatever the knobs, so switching one knob off does not reshuffle
the others. The hidden ground truth of ``zole.data.phone`` is the ideal rectified left-view
disparity: none of this changes it (the rectification error belongs to the camera the network
must cope with).
"""
from dataclasses import dataclass, fields
from typing import Optional

import cv2
import numpy as np

from .render import to_uint8

# Focal length of the wide camera over the image width. 2017-era dual-camera phones (iPhone 7
# Plus / 8 Plus / X wide, Huawei P9 / P10 / Mate 9, Xiaomi Mi 6) have 26..28 mm-equivalent wide
# lenses (f / W = f_equivalent / 36 mm = 0.72..0.78); 0.70..0.80 W is a 71..64 deg horizontal
# field of view, HFOV = 2 atan(W / 2f).
FOCAL_FRACTION_RANGE = (0.70, 0.80)
# The lens of PhoneCamera's vignetting (the camera does not know each pair's phone model).
NOMINAL_FOCAL_FRACTION = sum(FOCAL_FRACTION_RANGE) / 2
RAW_BITS = 10           # phone sensors read out 10-bit raw (IMX-class, Camera2 RAW10)
_RAW_WORKING = 64       # ISP works on the raw with 6 more bits (white-balance gains, demosaic)
DEMOSAIC_CODES = {"bilinear": cv2.COLOR_BayerBG2BGR, "ea": cv2.COLOR_BayerBG2BGR_EA}
# OpenCV's "BayerBG" conversion reads the RGGB layout (R at row 0, column 0; checked in the
# tests): channel (B, G, R) = (0, 1, 2) of each 2x2 site
_RGGB = ((2, 1), (1, 0))
# sRGB transfer function (IEC 61966-2-1): the ideal render is read as sRGB display values
_SRGB_KNEE_LINEAR = 0.0031308
_SRGB_KNEE_ENCODED = 0.04045
# Standard deviations of the Gaussian blur levels the defocus blends between, px (an octave
# apart: a blend of two neighbours stands for the blur in between, a mixture of two Gaussians
# where a real defocus point spread is a disc anyway)
_DEFOCUS_LEVELS = (0.0,) + tuple(0.5 * 2.0 ** k for k in range(8))
# The ideal render is linearised through a table at 1/64 of a display level (far below any
# noise here; clean() skips linear light altogether)
_DECODE_STEPS = 64
_AF_REGION = (0.3, 0.7)  # the autofocus point lies in the central part of the frame


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded 0..1 -> linear light 0..1 (float32)."""
    shape = np.shape(encoded)
    encoded = np.atleast_1d(np.clip(encoded, 0.0, 1.0).astype(np.float32))
    # cv2.pow: the same power as numpy's at a fraction of the time on whole images (it returns
    # a 1-D input as a column: reshape it back)
    curve = cv2.pow((encoded + np.float32(0.055)) / np.float32(1.055), 2.4).reshape(encoded.shape)
    linear = np.where(encoded <= _SRGB_KNEE_ENCODED, encoded / np.float32(12.92), curve)
    return linear.reshape(shape)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear light 0..1 -> sRGB-encoded 0..1."""
    shape = np.shape(linear)
    linear = np.atleast_1d(np.clip(linear, 0.0, 1.0).astype(np.float32))
    curve = np.float32(1.055) * cv2.pow(linear, 1 / 2.4).reshape(linear.shape) - np.float32(0.055)
    return np.where(linear <= _SRGB_KNEE_LINEAR, linear * np.float32(12.92), curve).reshape(shape)


def tone_table(tone: float, full: int) -> np.ndarray:
    """uint8 output for every linear code 0..65535 (code / ``full`` = linear 0..1, clipped):
    the tone curve sRGB^tone, quantised. A table keeps the per-pixel cost to one lookup."""
    linear = np.minimum(np.arange(1 << 16, dtype=np.float32) / np.float32(full), 1.0)
    return to_uint8(255.0 * cv2.pow(linear_to_srgb(linear), float(tone)).reshape(-1))


_DECODE_TABLE = srgb_to_linear(np.arange(255 * _DECODE_STEPS + 1, dtype=np.float32)
                               / np.float32(255 * _DECODE_STEPS))


def decode_display(image: np.ndarray) -> np.ndarray:
    """Float display values 0..255 (sRGB) -> linear light 0..1, by table lookup."""
    codes = np.clip(image * np.float32(_DECODE_STEPS) + np.float32(0.5), 0.0,
                    255 * _DECODE_STEPS).astype(np.uint16)
    return _DECODE_TABLE[codes]


def mosaic_rggb(image: np.ndarray) -> np.ndarray:
    """H x W x 3 BGR -> H x W Bayer raw, RGGB (one channel per pixel)."""
    raw = np.empty(image.shape[:2], dtype=image.dtype)
    for i in range(2):
        for j in range(2):
            raw[i::2, j::2] = image[i::2, j::2, _RGGB[i][j]]
    return raw


def _per_site(raw_shape, per_channel: np.ndarray) -> np.ndarray:
    """The (B, G, R) factors laid out on the RGGB mosaic."""
    out = np.empty(raw_shape, dtype=np.float32)
    for i in range(2):
        for j in range(2):
            out[i::2, j::2] = per_channel[_RGGB[i][j]]
    return out


def vignetting(height: int, width: int, strength: float, centre=(0.0, 0.0)) -> np.ndarray:
    """Relative illumination (cos^4 theta)^strength, H x W, theta the field angle of a lens of
    focal length NOMINAL_FOCAL_FRACTION * width whose axis meets the image at the centre shifted
    by ``centre`` (fractions of the width): cos^4 theta = (1 + r^2 / f^2)^-2."""
    focal = NOMINAL_FOCAL_FRACTION * width
    xs = np.arange(width, dtype=np.float32) - np.float32((width - 1) / 2 + centre[0] * width)
    ys = np.arange(height, dtype=np.float32) - np.float32((height - 1) / 2 + centre[1] * width)
    r2 = (xs[None, :] ** 2 + ys[:, None] ** 2) / np.float32(focal * focal)
    return cv2.pow(1.0 + r2, -2.0 * strength).reshape(r2.shape)


def defocus(image: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Blur of spatially varying std ``sigma`` (H x W, px): at each pixel the linear blend of
    the two Gaussian levels of ``_DEFOCUS_LEVELS`` around its sigma (a gather approximation: a
    blurred foreground does not spill over a sharp background, as a real defocused edge does)."""
    top = float(sigma.max())
    count = max(int(np.searchsorted(_DEFOCUS_LEVELS, top)) + 1, 2)
    levels = _DEFOCUS_LEVELS[:count]
    # sigma's position p on the level grid; walking up the levels, out = (1 - w) out + w B_k
    # with w = clip(p - k + 1, 0, 1) leaves B_j + (p - j)(B_{j+1} - B_j) for p in [j, j + 1]
    position = np.interp(sigma, levels, np.arange(count)).astype(np.float32)

    def level(k):
        if k == 0:
            return np.ascontiguousarray(image, dtype=np.float32)
        return cv2.GaussianBlur(image, (0, 0), levels[k], borderType=cv2.BORDER_REFLECT_101)

    # levels below the least blurred pixel's do not count: start from its level
    start = min(int(np.floor(position.min())), count - 2)
    out = level(start)
    for k in range(start + 1, count):
        weight = np.clip(position - np.float32(k - 1), 0.0, 1.0)
        out = cv2.blendLinear(out, level(k), 1.0 - weight, weight)
    return out


@dataclass(frozen=True)
class PhoneCamera:
    """Degradation knobs (``_left`` = main camera, ``_right`` = secondary); every one off gives
    :meth:`clean`. Defaults and their physical reasons: ``docs/phone_domain.md``.

    Attributes:
        vertical_shift: right view shifted vertically by up to this fraction of the width
            (uniform in [-v, v]): 0.5 px at 768 px (the paper's size), 0.21 px at 320.
        rotation_deg: right view rotated about its centre by up to this many degrees (uniform):
            0.05 deg moves a 768 px image's corners by 0.47 px.
        blur_sigma_left, blur_sigma_right: std of the optical blur, px of the image (pixel
            aperture, about 0.3 px, plus the lens).
        defocus_left, defocus_right: aperture diameter over baseline, A / B: the blur disc is
            (A / B) |d - d_focus| px wide (thin lens: c = A f |1/Z - 1/Z_focus|, d = f B / Z);
            needs the disparity maps (``apply``'s ``disp_left`` / ``disp_right``).
        focus_error: each camera focuses at the autofocus point's disparity times a factor
            drawn uniformly from [1 - e, 1 + e].
        vignetting_left, vignetting_right: exponent k of the residual falloff (cos^4 theta)^k
            that lens-shading correction leaves (0.2 darkens a 768 or 320 px corner by 22%).
        exposure_stops: each camera's exposure off by a factor 2^u, u uniform in [-e, e].
        shot_noise_left, shot_noise_right: shot-noise variance per unit linear signal, a =
            1 / electrons at full scale.
        read_noise_left, read_noise_right: read-noise std, fraction of full scale.
        demosaic: None (no colour filter: every pixel sees B, G, R) or the OpenCV demosaicing
            of the RGGB mosaic, ``"bilinear"`` or ``"ea"`` (edge-aware).
        white_balance: each camera's B and R white-balance gains (relative to G) off by factors
            drawn uniformly from [1 - w, 1 + w].
        tone_jitter: each camera's tone curve is sRGB^g, g = exp(u), u uniform in [-t, t].
        jpeg_quality: JPEG quality 1..100 both views are saved with, None = no JPEG.
    """
    vertical_shift: float = 0.5 / 768
    rotation_deg: float = 0.05
    blur_sigma_left: float = 0.35
    blur_sigma_right: float = 0.5
    defocus_left: float = 0.15
    defocus_right: float = 0.13
    focus_error: float = 0.1
    vignetting_left: float = 0.2
    vignetting_right: float = 0.3
    exposure_stops: float = 0.15
    shot_noise_left: float = 1 / 2000
    shot_noise_right: float = 1 / 800
    read_noise_left: float = 0.002
    read_noise_right: float = 0.005
    demosaic: Optional[str] = "ea"
    white_balance: float = 0.05
    tone_jitter: float = 0.08
    jpeg_quality: Optional[int] = 90

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name == "jpeg_quality":
                if value is not None and not (isinstance(value, (int, np.integer))
                                              and 1 <= value <= 100):
                    raise ValueError(f"jpeg_quality must be an int in 1..100 or None, "
                                     f"got {value!r}")
            elif field.name == "demosaic":
                if value is not None and value not in DEMOSAIC_CODES:
                    raise ValueError(f"demosaic must be None or one of {tuple(DEMOSAIC_CODES)}, "
                                     f"got {value!r}")
            elif not (isinstance(value, (int, float, np.number)) and np.isfinite(value)
                      and value >= 0):
                raise ValueError(f"PhoneCamera.{field.name} must be finite and >= 0, "
                                 f"got {value!r}")
        if self.focus_error >= 1 or self.white_balance >= 1:
            raise ValueError(f"focus_error and white_balance must be < 1 (got "
                             f"{self.focus_error}, {self.white_balance})")

    @classmethod
    def clean(cls) -> "PhoneCamera":
        """An ideal camera: every degradation off (pairs are the exact render, quantised)."""
        return cls(**{field.name: (None if field.name in ("demosaic", "jpeg_quality") else 0.0)
                      for field in fields(cls)})

    @property
    def uses_depth(self) -> bool:
        """Whether ``apply`` reads the disparity maps (defocus is on)."""
        return self.defocus_left > 0 or self.defocus_right > 0

    def _linear(self, side: str) -> bool:
        """Whether any stage of the ``side`` ("_left" / "_right") camera works on linear light;
        if none does, that view skips the sRGB round trip (``clean()`` returns exactly the
        quantised render, and a knob of one camera leaves the other's view as it was)."""
        own = any(getattr(self, name + side) > 0 for name in (
            "blur_sigma", "defocus", "vignetting", "shot_noise", "read_noise"))
        shared = any(getattr(self, name) > 0 for name in (
            "exposure_stops", "white_balance", "tone_jitter")) or self.demosaic is not None
        return own or shared

    def apply(self, left: np.ndarray, right: np.ndarray, rng: np.random.Generator,
              disp_left: Optional[np.ndarray] = None, disp_right: Optional[np.ndarray] = None):
        """Float32 H x W x 3 BGR ideal views (0..255) -> uint8 views as the phone saves them.

        ``disp_left`` / ``disp_right``: each view's disparity map (the surface seen at each pixel
        of that view), for the depth-dependent defocus; without them there is no defocus (the
        optical blur still applies). The autofocus point is drawn in the central part of the
        frame and both cameras focus on the disparity the left map has there.
        """
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3:
            raise ValueError(f"PhoneCamera.apply needs two H x W x 3 views of one size, got "
                             f"{left.shape} and {right.shape}")
        if (disp_left is None) != (disp_right is None):
            raise ValueError("pass both disparity maps (disp_left, disp_right) or neither")
        height, width = left.shape[:2]
        for name, disp in (("disp_left", disp_left), ("disp_right", disp_right)):
            if disp is not None and disp.shape != (height, width):
                raise ValueError(f"{name} must be {height} x {width}, got {disp.shape}")
        # every draw happens whatever the knobs, so one knob does not reshuffle the others
        shift = rng.uniform(-1.0, 1.0) * self.vertical_shift * width
        angle = rng.uniform(-1.0, 1.0) * self.rotation_deg
        af_point = rng.uniform(*_AF_REGION, 2)
        focus = 1.0 + self.focus_error * rng.uniform(-1.0, 1.0, 2)
        vignette_centre = rng.uniform(-0.03, 0.03, (2, 2))  # optical axis vs image centre
        exposure = 2.0 ** (self.exposure_stops * rng.uniform(-1.0, 1.0, 2))
        balance = 1.0 + self.white_balance * rng.uniform(-1.0, 1.0, (2, 3))
        balance[:, 1] = 1.0  # gains are relative to green, as an ISP's AWB
        tone = np.exp(self.tone_jitter * rng.uniform(-1.0, 1.0, 2))
        noise_rngs = rng.spawn(2)

        d_focus = None
        if disp_left is not None:
            row = int(round(af_point[1] * (height - 1)))
            col = int(round(af_point[0] * (width - 1)))
            d_focus = float(disp_left[row, col])
        views = []
        for k, (image, disp) in enumerate(((left, disp_left), (right, disp_right))):
            side = ("_left", "_right")[k]
            if not self._linear(side):
                # display values as rendered: clean() returns exactly to_uint8(render)
                signal = image.astype(np.float32)
                if k == 1 and (shift != 0.0 or angle != 0.0):
                    signal = self._misalign(signal, shift, angle, 255.0)
                views.append(self._save(to_uint8(signal)))
                continue
            signal = decode_display(image)
            if k == 1 and (shift != 0.0 or angle != 0.0):
                signal = self._misalign(signal, shift, angle, 1.0)
            # lens: optical blur and defocus (on linear light)
            blur = getattr(self, "blur_sigma" + side)
            aperture = getattr(self, "defocus" + side)
            if aperture > 0 and disp is not None:
                circle = np.float32(aperture) * np.abs(disp - np.float32(d_focus * focus[k]))
                # a uniform disc of diameter c has std c / 4 along each axis
                sigma = np.sqrt(np.float32(blur * blur) + (circle / np.float32(4.0)) ** 2)
                signal = defocus(signal, sigma.astype(np.float32))
            elif blur > 0:
                signal = cv2.GaussianBlur(signal, (0, 0), blur, borderType=cv2.BORDER_REFLECT_101)
            # sensor: the colour filter keeps one channel per pixel; vignetting and exposure
            # scale the light per pixel, so they are applied to the mosaic (a third the work)
            if self.demosaic is not None:
                signal = mosaic_rggb(signal)
            strength = getattr(self, "vignetting" + side)
            if strength > 0:
                light = vignetting(height, width, strength, vignette_centre[k])
                light *= np.float32(exposure[k])
                signal = signal * (light if signal.ndim == 2 else light[:, :, None])
            elif exposure[k] != 1.0:
                signal = signal * np.float32(exposure[k])
            # shot + read noise on the linear signal, then the full-scale clip
            shot = getattr(self, "shot_noise" + side)
            read = getattr(self, "read_noise" + side)
            if shot > 0 or read > 0:
                variance = np.float32(shot) * np.maximum(signal, 0.0) + np.float32(read * read)
                signal = signal + np.sqrt(variance) * noise_rngs[k].standard_normal(
                    signal.shape, dtype=np.float32)
            signal = np.clip(signal, 0.0, 1.0)
            # ISP: white balance, demosaicing (on 16-bit codes), tone curve, 8-bit output
            full = ((1 << RAW_BITS) - 1) * _RAW_WORKING
            if self.demosaic is not None:
                adc = np.rint(signal * np.float32((1 << RAW_BITS) - 1))  # the 10-bit ADC
                gains = _per_site(adc.shape, balance[k].astype(np.float32) * _RAW_WORKING)
                raw = np.clip(np.rint(adc * gains), 0, 65535).astype(np.uint16)
                codes = cv2.cvtColor(raw, DEMOSAIC_CODES[self.demosaic])
            else:
                balanced = signal * (balance[k] * full).astype(np.float32)
                codes = np.clip(np.rint(balanced), 0, 65535).astype(np.uint16)
            views.append(self._save(tone_table(tone[k], full)[codes]))
        return views[0], views[1]

    @staticmethod
    def _misalign(signal: np.ndarray, shift: float, angle: float, top: float) -> np.ndarray:
        height, width = signal.shape[:2]
        warp = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), angle, 1.0)
        warp[1, 2] += shift
        # bicubic: the error stays geometric (bilinear would also blur the right view)
        warped = cv2.warpAffine(signal, warp, (width, height), flags=cv2.INTER_CUBIC,
                                borderMode=cv2.BORDER_REFLECT_101)
        return np.clip(warped, 0.0, top)

    def _save(self, image: np.ndarray) -> np.ndarray:
        if self.jpeg_quality is None:
            return image
        quality = [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)]
        ok, encoded = cv2.imencode(".jpg", image, quality)
        if not ok:
            raise RuntimeError("OpenCV failed to JPEG-encode a view")
        return cv2.imdecode(encoded, cv2.IMREAD_COLOR)
