"""PhoneCamera: each degradation of the dual camera does what its physics says, on flat and
textured test images (no scene rendering: fast)."""
import dataclasses

import cv2
import numpy as np
import pytest

from zole.data.phone_camera import (DEMOSAIC_CODES, PhoneCamera, mosaic_rggb, srgb_to_linear,
                                    vignetting)
from zole.data.render import to_uint8

H, W = 96, 128
CLEAN = PhoneCamera.clean()


def camera(**knobs):
    return dataclasses.replace(CLEAN, **knobs)


def texture(seed=0, height=H, width=W):
    """A smooth random colour texture, float 0..255 (fine detail at a few px)."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (height, width, 3)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.2)
    return np.clip((noise - noise.mean()) * 4 + 128, 0, 255).astype(np.float32)


def flat(level, height=H, width=W, colour=(1.0, 1.0, 1.0)):
    return np.full((height, width, 3), level, np.float32) * np.asarray(colour, np.float32)


def ramp_disparity(height=H, width=W):
    """A disparity map 2..20 px rising from left to right (defocus needs one)."""
    ramp = np.linspace(2, 20, width, dtype=np.float32)[None]
    return np.ascontiguousarray(np.broadcast_to(ramp, (height, width)))


def linear(image):
    return srgb_to_linear(image.astype(np.float32) / 255.0)


def test_knob_checks_and_clean():
    names = {f.name for f in dataclasses.fields(PhoneCamera)}
    assert all(getattr(CLEAN, name) in (0.0, None) for name in names)
    default = PhoneCamera()
    # the secondary camera is the worse one: more noise, blur and vignetting
    assert default.shot_noise_right > default.shot_noise_left > 0
    assert default.read_noise_right > default.read_noise_left > 0
    assert default.blur_sigma_right > default.blur_sigma_left > 0
    assert default.vignetting_right > default.vignetting_left > 0
    with pytest.raises(ValueError, match="shot_noise_left"):
        PhoneCamera(shot_noise_left=-1.0)
    with pytest.raises(ValueError, match="jpeg_quality"):
        PhoneCamera(jpeg_quality=0)
    with pytest.raises(ValueError, match="demosaic"):
        PhoneCamera(demosaic="vng")
    with pytest.raises(ValueError, match="two H x W x 3"):
        default.apply(flat(100), flat(100, width=W + 1), np.random.default_rng(0))
    with pytest.raises(ValueError, match="both disparity maps"):
        default.apply(flat(100), flat(100), np.random.default_rng(0), disp_left=ramp_disparity())


def test_clean_is_the_exact_quantised_render():
    left, right = texture(1), texture(2)
    out_left, out_right = CLEAN.apply(left, right, np.random.default_rng(0))
    np.testing.assert_array_equal(out_left, to_uint8(left))
    np.testing.assert_array_equal(out_right, to_uint8(right))


LEFT_ONLY = ("blur_sigma_left", "defocus_left", "vignetting_left", "shot_noise_left",
             "read_noise_left")
RIGHT_ONLY = ("blur_sigma_right", "defocus_right", "vignetting_right", "shot_noise_right",
              "read_noise_right", "vertical_shift", "rotation_deg")
BOTH = ("exposure_stops", "white_balance", "tone_jitter", "demosaic", "jpeg_quality")


@pytest.mark.parametrize("knob", LEFT_ONLY + RIGHT_ONLY + BOTH)
def test_each_knob_changes_the_views_it_should(knob):
    """Per-camera knobs touch their own view; the rectification error is the right camera's;
    exposure, white balance, tone, Bayer and JPEG happen in both cameras."""
    default = PhoneCamera()
    value = getattr(default, knob)
    if knob == "vertical_shift":
        value = 0.01
    changed = camera(**{knob: value})
    left, right, disp = texture(3), texture(4), ramp_disparity()
    reference = CLEAN.apply(left, right, np.random.default_rng(5), disp, disp)
    out = changed.apply(left, right, np.random.default_rng(5), disp, disp)
    left_changed = not np.array_equal(reference[0], out[0])
    right_changed = not np.array_equal(reference[1], out[1])
    assert left_changed == (knob in LEFT_ONLY + BOTH), knob
    assert right_changed == (knob in RIGHT_ONLY + BOTH), knob


def test_every_draw_happens_whatever_the_knobs():
    """Switching a right-camera knob on does not change what the left camera's random draws
    (exposure, white balance, tone, noise) give."""
    base = camera(exposure_stops=0.3, white_balance=0.1, tone_jitter=0.1, shot_noise_left=1e-3)
    more = dataclasses.replace(base, vertical_shift=0.01, rotation_deg=0.1, shot_noise_right=1e-3)
    left, right = texture(6), texture(7)
    a = base.apply(left, right, np.random.default_rng(8))
    b = more.apply(left, right, np.random.default_rng(8))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[1], b[1])


def _noise_variance(cam, level, view):
    """Variance of the linear signal on a flat grey view, per level."""
    out = cam.apply(flat(level), flat(level), np.random.default_rng(int(level)))[view]
    return float(linear(out)[8:-8, 8:-8].var(axis=(0, 1)).mean())


def test_shot_noise_grows_with_the_signal():
    """Poisson: the variance of the linear signal is a x (a = 1 / full-scale electrons)."""
    a = 1 / 500
    shot = camera(shot_noise_left=a, shot_noise_right=a)
    levels = (40.0, 100.0, 180.0)
    variances = [_noise_variance(shot, level, 0) for level in levels]
    assert variances[0] < variances[1] < variances[2]
    for level, variance in zip(levels, variances):
        signal = float(srgb_to_linear(np.float32(level / 255.0)))
        assert variance == pytest.approx(a * signal, rel=0.25), level


def test_read_noise_does_not_depend_on_the_signal():
    read = camera(read_noise_left=0.01, read_noise_right=0.01)
    variances = [_noise_variance(read, level, 0) for level in (60.0, 120.0, 200.0)]
    for variance in variances:
        assert variance == pytest.approx(0.01 ** 2, rel=0.25)


def test_secondary_camera_is_noisier_by_default():
    noise = {name: getattr(PhoneCamera(), name) for name in (
        "shot_noise_left", "shot_noise_right", "read_noise_left", "read_noise_right")}
    cam = camera(**noise)
    assert _noise_variance(cam, 120.0, 1) > 1.5 * _noise_variance(cam, 120.0, 0)


def test_vignetting_darkens_the_corners_as_cos4():
    cam = camera(vignetting_left=0.2, vignetting_right=0.3)
    left, right = cam.apply(flat(180), flat(180), np.random.default_rng(0))
    for image, strength in ((left, 0.2), (right, 0.3)):
        lin = linear(image).mean(axis=2)
        centre = lin[H // 2 - 4:H // 2 + 4, W // 2 - 4:W // 2 + 4].mean()
        corner = lin[:4, :4].mean()
        # theta at the corner: tan = half-diagonal / (0.75 W); the axis may sit 3% off-centre
        tan2 = ((W / 2) ** 2 + (H / 2) ** 2) / (0.75 * W) ** 2
        assert corner / centre == pytest.approx((1 + tan2) ** (-2 * strength), abs=0.05)
    assert linear(right)[:4, :4].mean() < linear(left)[:4, :4].mean()
    np.testing.assert_allclose(vignetting(H, W, 0.0), 1.0)


def _detail(image, region):
    """Mean squared Laplacian over a region: fine detail left after blur."""
    lap = cv2.Laplacian(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32), cv2.CV_32F)
    return float((lap[region] ** 2).mean())


def test_defocus_grows_away_from_the_focus_plane():
    """The central part (where the autofocus point lies) is at one disparity, the border 24 px
    nearer: the border loses its detail, the centre keeps it; without maps there is none."""
    disp = np.full((H, W), 30.0, np.float32)
    disp[H // 4:3 * H // 4, W // 4:3 * W // 4] = 6.0
    cam = camera(defocus_left=0.15, defocus_right=0.15)
    image = texture(9)
    clean = CLEAN.apply(image, image, np.random.default_rng(0))[0]
    out = cam.apply(image, image, np.random.default_rng(0), disp, disp)[0]
    centre = (slice(H // 4 + 4, 3 * H // 4 - 4), slice(W // 4 + 4, 3 * W // 4 - 4))
    border = (slice(0, H // 4 - 4), slice(None))
    assert _detail(out, centre) > 0.8 * _detail(clean, centre)
    assert _detail(out, border) < 0.5 * _detail(clean, border)
    no_maps = cam.apply(image, image, np.random.default_rng(0))[0]
    # (up to the rounding of the linear-light round trip)
    assert np.abs(no_maps.astype(int) - clean).max() <= 1


def test_exposure_and_white_balance_differ_between_the_cameras():
    exposure = camera(exposure_stops=0.3)
    left, right = exposure.apply(flat(120), flat(120), np.random.default_rng(1))
    ratio = linear(right).mean() / linear(left).mean()
    assert ratio != pytest.approx(1.0, abs=0.01) and 2 ** -0.6 <= ratio <= 2 ** 0.6
    balance = camera(white_balance=0.1)
    left, right = balance.apply(flat(120), flat(120), np.random.default_rng(2))
    gains = linear(right).mean(axis=(0, 1)) / linear(left).mean(axis=(0, 1))
    assert gains[1] == pytest.approx(1.0, abs=0.01)  # gains are relative to green
    assert np.abs(gains[[0, 2]] - 1).max() > 0.01 and np.all(np.abs(gains - 1) <= 0.22)


def test_tone_curve_keeps_black_and_white():
    tone = camera(tone_jitter=0.2)
    for rng_seed in range(3):
        left, right = tone.apply(flat(0), flat(255), np.random.default_rng(rng_seed))
        assert left.max() == 0 and right.min() == 255
    left, right = tone.apply(flat(128), flat(128), np.random.default_rng(0))
    assert abs(int(left[0, 0, 0]) - int(right[0, 0, 0])) >= 2


def test_bayer_layout_and_demosaicing():
    """The mosaic is the RGGB layout OpenCV's BayerBG conversion reads (a flat colour comes back
    as itself); fine colour detail gets demosaicing errors."""
    colour = np.array([60, 300, 900], np.uint16)
    raw = mosaic_rggb(np.ones((16, 16, 3), np.uint16) * colour)
    assert raw[0, 0] == 900 and raw[0, 1] == 300 and raw[1, 1] == 60  # R G / G B
    for code in DEMOSAIC_CODES.values():
        np.testing.assert_array_equal(cv2.cvtColor(raw, code)[4:-4, 4:-4],
                                      np.broadcast_to(colour, (8, 8, 3)))
    cam = camera(demosaic="ea")
    flat_out = cam.apply(flat(150, colour=(0.5, 0.8, 1.0)), flat(150), np.random.default_rng(0))[0]
    expected = to_uint8(flat(150, colour=(0.5, 0.8, 1.0)))
    assert np.abs(flat_out[4:-4, 4:-4].astype(int) - expected[4:-4, 4:-4]).max() <= 1
    image = texture(10)
    out = cam.apply(image, image, np.random.default_rng(0))[0]
    assert np.abs(out.astype(np.float32) - image).mean() > 2.0


def test_rectification_error_shifts_the_right_view_vertically():
    """A horizontal grating of period P: the right view's rows are the left's moved by the
    drawn shift s, right(y) = left(y - s), read off the grating's phase."""
    size, period = 128, 16.0
    cam = camera(vertical_shift=0.01)
    rows = np.arange(size, dtype=np.float32)[:, None, None]
    image = np.broadcast_to(128 + 60 * np.sin(2 * np.pi * rows / period), (size, size, 3))
    image = np.ascontiguousarray(image, dtype=np.float32)
    expected = np.random.default_rng(3).uniform(-1.0, 1.0) * 0.01 * size  # the first draw
    left, right = cam.apply(image, image, np.random.default_rng(3))
    np.testing.assert_array_equal(left, to_uint8(image))
    inner = np.arange(16, 112)  # whole periods, away from the reflected border
    phasor = np.exp(-2j * np.pi * inner / period)
    phases = [np.angle((v[inner].mean(axis=(1, 2)) * phasor).sum()) for v in (left, right)]
    measured = -(phases[1] - phases[0]) * period / (2 * np.pi)
    assert abs(expected) > 0.2 and measured == pytest.approx(expected, abs=0.05)
    # the default is a fraction of a pixel: 0.5 px at the paper's 768 px width
    assert PhoneCamera().vertical_shift * 768 == pytest.approx(0.5)
