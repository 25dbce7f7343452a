"""``PhoneCamera``: the degradations of a smartphone dual camera, as documented knobs.

The paper (Sec. 1, 3.1) names the causes of generalisation glitches on real pairs: noise,
photometric distortions and imperfect rectification, to different extents per stereo module.
:meth:`PhoneCamera.apply` turns an ideal float render of a pair into what a phone delivers,
in this order (the physical order of a capture pipeline):

1. rectification error (right view only): a vertical shift and a tiny rotation about the
   image centre (bilinear warp, reflected border);
2. optics blur, a Gaussian per view;
3. photometric mismatch (right view relative to left): colour cast (per-channel white
   balance), exposure gain, then a tone curve with another gamma, I = 255 (g c I / 255)^gamma;
4. sensor noise, Gaussian, its own strength per view;
5. 8-bit quantisation, then JPEG compression of each view.

The right view is the secondary camera (smaller sensor, cheaper optics), hence noisier and
blurrier by default. Random amounts (gain, gamma, cast, shift, rotation) are drawn per pair
from the generator passed to ``apply``; fixed ones (noise, blur, JPEG) are the same for all
pairs. The hidden ground truth of ``zole.data.phone`` is the ideal rectified left-view
disparity: the rectification error belongs to the camera the network must cope with.
"""
from dataclasses import dataclass, fields
from typing import Optional

import cv2
import numpy as np

from .render import to_uint8


@dataclass(frozen=True)
class PhoneCamera:
    """Degradation knobs; every one off gives :meth:`clean`.

    Attributes:
        noise_sigma_left: std of additive Gaussian sensor noise on the left (main) view, in
            0..255 units.
        noise_sigma_right: same for the right (secondary, smaller-sensor) view.
        gain_jitter: right-view exposure gain drawn uniformly from [1 - j, 1 + j].
        gamma_jitter: right-view tone-curve exponent drawn uniformly from [1 - j, 1 + j].
        color_cast: right-view per-channel (B, G, R) white-balance factors, each drawn
            uniformly from [1 - c, 1 + c].
        vertical_shift_px: right view shifted vertically by a value drawn from [-v, v] px
            (residual rectification error, sub-pixel to 1 px).
        rotation_deg: right view rotated about its centre by an angle drawn from [-r, r]
            degrees (0.1 deg moves a 320 px image's corners by ~0.4 px).
        blur_sigma_left: std in px of the Gaussian optics blur of the left view (0 = none).
        blur_sigma_right: same for the right view.
        jpeg_quality: JPEG quality 1..100 both views are compressed with, None = no JPEG.
    """
    noise_sigma_left: float = 2.0
    noise_sigma_right: float = 4.0
    gain_jitter: float = 0.12
    gamma_jitter: float = 0.12
    color_cast: float = 0.06
    vertical_shift_px: float = 1.0
    rotation_deg: float = 0.1
    blur_sigma_left: float = 0.5
    blur_sigma_right: float = 0.9
    jpeg_quality: Optional[int] = 88

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name == "jpeg_quality":
                if value is not None and not (isinstance(value, (int, np.integer))
                                              and 1 <= value <= 100):
                    raise ValueError(f"jpeg_quality must be an int in 1..100 or None, "
                                     f"got {value!r}")
            elif not (np.isfinite(value) and value >= 0):
                raise ValueError(f"PhoneCamera.{field.name} must be finite and >= 0, got {value!r}")
        if self.gain_jitter >= 1 or self.gamma_jitter >= 1 or self.color_cast >= 1:
            raise ValueError("gain_jitter, gamma_jitter and color_cast must be < 1 "
                             f"(got {self.gain_jitter}, {self.gamma_jitter}, {self.color_cast})")

    @classmethod
    def clean(cls) -> "PhoneCamera":
        """An ideal camera: every degradation off (pairs are the exact render, quantised)."""
        return cls(noise_sigma_left=0.0, noise_sigma_right=0.0, gain_jitter=0.0,
                   gamma_jitter=0.0, color_cast=0.0, vertical_shift_px=0.0, rotation_deg=0.0,
                   blur_sigma_left=0.0, blur_sigma_right=0.0, jpeg_quality=None)

    def apply(self, left: np.ndarray, right: np.ndarray, rng: np.random.Generator):
        """Float32 H x W x 3 BGR ideal views -> uint8 degraded views."""
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3:
            raise ValueError(f"PhoneCamera.apply needs two H x W x 3 views of one size, got "
                             f"{left.shape} and {right.shape}")
        height, width = left.shape[:2]
        # every draw happens whatever the knobs, so one knob does not reshuffle the others
        gain = rng.uniform(1 - self.gain_jitter, 1 + self.gain_jitter)
        gamma = rng.uniform(1 - self.gamma_jitter, 1 + self.gamma_jitter)
        cast = rng.uniform(1 - self.color_cast, 1 + self.color_cast, 3)
        shift = rng.uniform(-self.vertical_shift_px, self.vertical_shift_px)
        angle = rng.uniform(-self.rotation_deg, self.rotation_deg)
        noise_rng_left, noise_rng_right = rng.spawn(2)

        if shift != 0.0 or angle != 0.0:
            warp = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), angle, 1.0)
            warp[1, 2] += shift
            right = cv2.warpAffine(right, warp, (width, height), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT_101)
        views = []
        for image, blur, noise, noise_rng, photometric in (
                (left, self.blur_sigma_left, self.noise_sigma_left, noise_rng_left, False),
                (right, self.blur_sigma_right, self.noise_sigma_right, noise_rng_right, True)):
            image = image.astype(np.float32)
            if blur > 0:
                image = cv2.GaussianBlur(image, (0, 0), blur, borderType=cv2.BORDER_REFLECT_101)
            if photometric and (gain != 1.0 or gamma != 1.0 or (cast != 1.0).any()):
                scaled = np.clip(image * (gain * cast).astype(np.float32) / 255.0, 0.0, 1.0)
                image = 255.0 * scaled ** np.float32(gamma)
            if noise > 0:
                image = image + np.float32(noise) * noise_rng.standard_normal(image.shape,
                                                                             dtype=np.float32)
            image = to_uint8(image)
            if self.jpeg_quality is not None:
                ok, encoded = cv2.imencode(".jpg", image,
                                           [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
                if not ok:
                    raise RuntimeError("OpenCV failed to JPEG-encode a view")
                image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
            views.append(image)
        return views[0], views[1]
