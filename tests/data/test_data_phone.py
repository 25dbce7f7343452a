"""PhoneStereo / PhoneGroundTruth: the phone-like target domain, its hidden ground truth, its
geometry (d = f B / Z of a phone's dual camera) and its content (thin structures, fine detail)."""
import cv2
import numpy as np
import pytest
from torch.utils.data import DataLoader, Dataset

from zole.data import MixedStereo, PhoneCamera, PhoneStereo, SyntheticStereo, collate_stereo
from zole.data.phone import (BASELINE_RANGE_M, NEAREST_M, PHONE_MAX_DISPARITY_FRACTION,
                             PHONE_SPLIT_SIZES, SCENE_KINDS, PhoneGroundTruth, _Plane,
                             phone_ground_truth, sample_phone_rig)
from zole.data.phone_camera import FOCAL_FRACTION_RANGE
from zole.data.phone_content import (fine_fabric_texture, fine_grain_texture, print_texture,
                                     texture_at_scale)
from zole.data.render import render_view, to_uint8

H, W = 64, 96


def phone(split="train", camera=None, num_pairs=3, seed=0, height=H, width=W):
    return PhoneStereo(split, num_pairs=num_pairs, height=height, width=width, camera=camera,
                       seed=seed)


def test_default_splits_and_contract():
    assert {s: len(PhoneStereo(s)) for s in ("train", "val", "test")} == PHONE_SPLIT_SIZES
    assert PHONE_SPLIT_SIZES == {"train": 400, "val": 48, "test": 48}
    sample = phone()[0]
    assert sample["left"].shape == (H, W, 3) and sample["left"].dtype == np.uint8
    assert sample["domain"] == "target" and sample["name"] == "phone/train/000000"
    with pytest.raises(ValueError, match="split"):
        PhoneStereo("validation")
    with pytest.raises(ValueError, match="camera"):
        PhoneStereo(camera="phone")


def test_no_ground_truth_on_the_training_path():
    """PhoneStereo never returns disparity, and the mixed training loader never yields any
    for target pairs, whatever the split."""
    for split in ("train", "val", "test"):
        dataset = phone(split, num_pairs=2)
        assert all(dataset[i]["disp"] is None for i in range(2))
    mixed = MixedStereo(phone(num_pairs=3), SyntheticStereo(3, H, W), seed=0)
    loader = DataLoader(mixed, batch_size=3, shuffle=False, collate_fn=collate_stereo)
    target_seen = 0
    for batch in loader:
        target = ~batch["is_synthetic"]
        target_seen += int(target.sum())
        assert not batch["has_disp"][target].any()
        assert batch["disp"][target].isnan().all()
        assert batch["has_disp"][~target].all()
    assert target_seen == 3


def test_deterministic_and_disjoint_splits():
    first = phone()[1]
    np.testing.assert_array_equal(first["left"], phone()[1]["left"])
    np.testing.assert_array_equal(first["right"], phone()[1]["right"])
    others = [phone("val")[1], phone("test")[1], phone(seed=1)[1], phone()[0]]
    assert all(not np.array_equal(first["left"], other["left"]) for other in others)


def test_ground_truth_is_separate_and_phone_sized():
    dataset = phone(num_pairs=3)
    truth = PhoneGroundTruth.for_dataset(dataset)
    assert len(truth) == 3 and not isinstance(truth, Dataset)  # not loader material
    disp = truth[2]
    np.testing.assert_array_equal(disp, phone_ground_truth("train", 2, num_pairs=3,
                                                           height=H, width=W))
    assert disp.shape == (H, W) and disp.dtype == np.float32
    xs = np.broadcast_to(np.arange(W)[None, :], (H, W))
    assert (xs - disp)[np.isfinite(disp)].min() >= 0  # NaN rule: match leaves the image
    # the camera does not change the ground truth
    np.testing.assert_array_equal(disp, PhoneGroundTruth.for_dataset(
        phone(camera=PhoneCamera.clean()))[2])
    # a phone's small disparities: 0 < d <= f B / 0.16 m <= 0.1 W
    assert PHONE_MAX_DISPARITY_FRACTION == pytest.approx(
        FOCAL_FRACTION_RANGE[1] * BASELINE_RANGE_M[1] / NEAREST_M) == pytest.approx(0.1)
    for index in range(3):
        disp, rig = truth[index], truth.scene(index).rig
        finite = disp[np.isfinite(disp)]
        assert 0 < finite.min() and finite.max() <= rig.cap + 1e-3
        assert rig.cap <= PHONE_MAX_DISPARITY_FRACTION * W + 1e-6
        assert np.isnan(disp).mean() < 0.2
    capped = PhoneGroundTruth("train", num_pairs=3, height=H, width=W, max_disparity=3.0)
    assert all(np.nanmax(capped[i]) <= 3.0 + 1e-3 for i in range(3))


def test_disparity_is_focal_times_baseline_over_depth():
    """Every renderer plane is a 3-D plane n . X = h seen by the phone: at the image point of
    any 3-D point on it, d = f B / Z."""
    rng = np.random.default_rng(0)
    rig = sample_phone_rig(rng, 320, 320)
    assert FOCAL_FRACTION_RANGE[0] * 320 <= rig.focal <= FOCAL_FRACTION_RANGE[1] * 320
    assert BASELINE_RANGE_M[0] <= rig.baseline <= BASELINE_RANGE_M[1]
    assert rig.cap == pytest.approx(rig.focal * rig.baseline / NEAREST_M)
    x0, y0 = rig.principal()
    for _ in range(5):
        normal = rng.normal(size=3) + np.array([0.0, 0.0, 3.0])
        plane = _Plane(rig, normal, rng.uniform(0.3, 3.0))
        layer = plane.layer()
        for _ in range(5):
            # a point on the plane: along a random ray, where the ray meets it
            ray = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 1.0])
            depth = plane.distance / float(plane.normal @ ray)
            x, y = x0 + rig.focal * ray[0], y0 + rig.focal * ray[1]
            assert layer.disparity(x, y) == pytest.approx(rig.fb / depth, rel=1e-9)


def test_disparity_scales_with_the_width():
    """The domain is expressed in widths: the same scene at twice the size has twice the
    disparities (compared through their quantiles)."""
    small = PhoneGroundTruth("test", num_pairs=2, height=H, width=W)
    large = PhoneGroundTruth("test", num_pairs=2, height=2 * H, width=2 * W)
    for index in range(2):
        quantiles = [np.nanpercentile(t[index], (10, 50, 90)) / width
                     for t, width in ((small, W), (large, 2 * W))]
        np.testing.assert_allclose(quantiles[0], quantiles[1], rtol=0.05, atol=0.002)


def test_clean_camera_gives_the_exact_render():
    dataset = phone("val", camera=PhoneCamera.clean(), num_pairs=2)
    truth = PhoneGroundTruth.for_dataset(dataset)
    for index in range(2):
        sample, render = dataset[index], truth.render(index)
        np.testing.assert_array_equal(sample["left"], to_uint8(render.left))
        np.testing.assert_array_equal(sample["right"], to_uint8(render.right))


def _boundaries(labels):
    """Pixels next to a change of ``labels`` (4-neighbours), grown by one pixel."""
    edge = np.zeros(labels.shape, bool)
    across, down = labels[:, 1:] != labels[:, :-1], labels[1:] != labels[:-1]
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    edge[1:] |= down
    edge[:-1] |= down
    return cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _warp_error(render, disp, shift=0.0):
    """|left(x, y) - right(x - d + shift, y)| (Lanczos resampling of the ideal right view)."""
    height, width = disp.shape
    xs = np.broadcast_to(np.arange(width, dtype=np.float32)[None], (height, width))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(height, dtype=np.float32)[:, None],
                                              (height, width)))
    match = (xs - disp + np.float32(shift)).astype(np.float32)
    warped = cv2.remap(render.right, match, ys, cv2.INTER_LANCZOS4)
    return np.abs(warped - render.left).mean(axis=2), match


def test_ground_truth_warps_the_clean_right_view_onto_the_left():
    """On pixels seen in both views (not occluded, match inside the right image, away from
    object outlines, where resampling straddles two surfaces), the ideal right view resampled
    at x - d reproduces the ideal left view; 1 px off, it does not."""
    truth = PhoneGroundTruth("test", num_pairs=3, height=H, width=W)
    for index in range(3):
        render = truth.render(index, with_occlusion=True)
        owner = render_view(truth.scene(index).layers, H, W, "left", with_colour=False)[2]
        error, match = _warp_error(render, render.disp)
        visible = (~render.occluded & (match >= 2) & (match <= W - 3) & ~_boundaries(owner)
                   & ~cv2.dilate(render.occluded.astype(np.uint8), np.ones((1, 5), np.uint8))
                   .astype(bool))
        assert visible.mean() > 0.4
        off = min(float(_warp_error(render, render.disp, shift)[0][visible].mean())
                  for shift in (-1.0, 1.0))
        assert np.median(error[visible]) < 1.5, index
        assert error[visible].mean() < 0.4 * off, (index, error[visible].mean(), off)


def test_default_camera_degrades_the_pair(match_error):
    clean = phone(camera=PhoneCamera.clean(), num_pairs=2)
    degraded = phone(num_pairs=2)
    truth = PhoneGroundTruth.for_dataset(degraded)
    for index in range(2):
        a, b, disp = clean[index], degraded[index], truth[index]
        assert (match_error(b["left"], b["right"], disp)
                > match_error(a["left"], a["right"], disp) + 1.0)


def _thin_share(owner, width=5):
    """Share of pixels in structures narrower than ``width`` px: what a width x width opening
    of each surface's region removes."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (width, width))
    thin = np.zeros(owner.shape, bool)
    for k in np.unique(owner):
        region = (owner == k).astype(np.uint8)
        thin |= region.astype(bool) & ~cv2.morphologyEx(region, cv2.MORPH_OPEN, kernel).astype(bool)
    return thin.mean()


def test_thin_structures_and_scene_kinds():
    """At 320 px width, scenes hold structures under 5 px wide (stems, cables, strands) in a
    visible share of their pixels, and all four kinds of daily scene occur."""
    truth = PhoneGroundTruth("test", num_pairs=8, height=160, width=320)
    shares, kinds, materials = [], set(), set()
    for index in range(8):
        scene = truth.scene(index)
        kinds.add(scene.kind)
        materials.update(scene.materials)
        assert any(scene.thin)
        owner = render_view(scene.layers, 160, 320, "left", with_colour=False)[2]
        shares.append(_thin_share(owner))
    assert np.mean(shares) > 0.01 and np.mean(np.array(shares) > 0.003) >= 0.75, shares
    more = {PhoneGroundTruth("train", num_pairs=16).scene(i).kind for i in range(16)}
    assert kinds | more == {kind.name for kind in SCENE_KINDS}
    assert {"print", "leaf", "plain"} <= materials


@pytest.mark.parametrize("texture", [print_texture, fine_fabric_texture, fine_grain_texture])
def test_fine_textures_are_fine(texture):
    """Fine detail: most of the contrast of print, fabric and grain lies at periods under 8 px
    (at 320 px width), where the indoor families have little."""
    rng = np.random.default_rng(0)
    shares = []
    for _ in range(4):
        grey = texture(rng, 128, 128).mean(axis=2)
        power = np.abs(np.fft.fft2(grey - grey.mean())) ** 2
        f = np.hypot(*np.meshgrid(np.fft.fftfreq(128), np.fft.fftfreq(128)))
        shares.append(power[f > 1 / 8].sum() / power.sum())
    assert np.mean(shares) > 0.3, shares


def test_textures_scale_with_the_width():
    """A texture made for twice the width has its detail twice as large: its gradients are
    about half as steep."""
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    reference = texture_at_scale("fabric", rng_a, 128, 128, 1.0).mean(axis=2)
    doubled = texture_at_scale("fabric", rng_b, 256, 256, 2.0).mean(axis=2)
    steepness = [float(np.abs(np.diff(t, axis=1)).mean() / t.std()) for t in (reference, doubled)]
    assert steepness[1] < 0.7 * steepness[0], steepness
