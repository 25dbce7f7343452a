"""PhoneStereo / PhoneCamera / PhoneGroundTruth: target domain with hidden ground truth."""
import dataclasses

import numpy as np
import pytest
from torch.utils.data import DataLoader, Dataset

from zole.data import MixedStereo, PhoneCamera, PhoneStereo, SyntheticStereo, collate_stereo
from zole.data.phone import (PHONE_SPLIT_SIZES, PhoneGroundTruth, phone_ground_truth)

H, W = 64, 96


def phone(split="train", camera=None, num_pairs=3, seed=0):
    return PhoneStereo(split, num_pairs=num_pairs, height=H, width=W, camera=camera, seed=seed)


def test_default_splits_and_contract():
    assert {s: len(PhoneStereo(s)) for s in ("train", "val", "test")} == PHONE_SPLIT_SIZES
    assert PHONE_SPLIT_SIZES == {"train": 400, "val": 48, "test": 48}
    sample = phone()[0]
    assert sample["left"].shape == (H, W, 3) and sample["left"].dtype == np.uint8
    assert sample["domain"] == "target" and sample["name"] == "phone/train/000000"
    with pytest.raises(ValueError, match="split"):
        PhoneStereo("validation")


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


def test_ground_truth_is_separate_and_consistent():
    dataset = phone(num_pairs=3)
    truth = PhoneGroundTruth.for_dataset(dataset)
    assert len(truth) == 3 and not isinstance(truth, Dataset)  # not loader material
    disp = truth[2]
    np.testing.assert_array_equal(disp, phone_ground_truth("train", 2, num_pairs=3,
                                                           height=H, width=W))
    finite = disp[np.isfinite(disp)]
    assert disp.shape == (H, W) and disp.dtype == np.float32
    assert finite.min() >= 0 and finite.max() <= 0.075 * W + 1e-4  # phone-sized disparities
    xs = np.broadcast_to(np.arange(W)[None, :], (H, W))
    assert (xs - disp)[np.isfinite(disp)].min() >= 0  # NaN rule: match leaves the image
    assert np.isnan(disp).mean() < 0.2
    # the camera does not change the ground truth
    np.testing.assert_array_equal(disp, PhoneGroundTruth.for_dataset(
        phone(camera=PhoneCamera.clean()))[2])


def test_clean_camera_pairs_match_geometrically(match_error):
    dataset = phone(camera=PhoneCamera.clean(), num_pairs=3)
    truth = PhoneGroundTruth.for_dataset(dataset)
    for index in range(3):
        sample, disp = dataset[index], truth[index]
        at_match = match_error(sample["left"], sample["right"], disp)
        shifted = match_error(sample["left"], sample["right"], disp, shift=3.0)
        assert at_match < 5.0 and at_match < 0.5 * shifted, (at_match, shifted)


def _colour_gap(sample):
    """Largest difference of per-channel means between the two views."""
    return np.abs(sample["left"].mean((0, 1)) - sample["right"].mean((0, 1))).max()


def test_default_camera_degrades_the_pair(match_error):
    clean = phone(camera=PhoneCamera.clean(), num_pairs=3)
    degraded = phone(num_pairs=3)
    truth = PhoneGroundTruth.for_dataset(degraded)
    for index in range(3):
        a, b, disp = clean[index], degraded[index], truth[index]
        assert (match_error(b["left"], b["right"], disp)
                > match_error(a["left"], a["right"], disp) + 1.0)
        assert _colour_gap(b) > _colour_gap(a) + 1.0  # photometric mismatch between views


def test_noise_strength_differs_per_view():
    default = PhoneCamera()
    assert default.noise_sigma_right > default.noise_sigma_left > 0
    noise_only = dataclasses.replace(PhoneCamera.clean(),
                                     noise_sigma_left=default.noise_sigma_left,
                                     noise_sigma_right=default.noise_sigma_right)
    clean = phone(camera=PhoneCamera.clean(), num_pairs=1)[0]
    noisy = phone(camera=noise_only, num_pairs=1)[0]
    for view, sigma in (("left", default.noise_sigma_left), ("right", default.noise_sigma_right)):
        residual = noisy[view].astype(np.float32) - clean[view].astype(np.float32)
        assert residual.std() == pytest.approx(sigma, rel=0.15), view


@pytest.mark.parametrize("knob, value", [
    ("noise_sigma_left", 3.0), ("noise_sigma_right", 3.0), ("gain_jitter", 0.2),
    ("gamma_jitter", 0.2), ("color_cast", 0.1), ("vertical_shift_px", 1.0),
    ("rotation_deg", 0.5), ("blur_sigma_left", 1.0), ("blur_sigma_right", 1.0),
    ("jpeg_quality", 50)])
def test_each_knob_changes_the_views_it_should(knob, value):
    clean = PhoneCamera.clean()
    camera = dataclasses.replace(clean, **{knob: value})
    reference = phone(camera=clean, num_pairs=1)[0]
    changed = phone(camera=camera, num_pairs=1)[0]
    left_changed = not np.array_equal(reference["left"], changed["left"])
    right_changed = not np.array_equal(reference["right"], changed["right"])
    # left knobs touch the left view only; everything else models the secondary camera,
    # except JPEG, which compresses both views
    assert left_changed == (knob.endswith("_left") or knob == "jpeg_quality")
    assert right_changed == (not knob.endswith("_left"))


def test_camera_knob_checks():
    fields = {f.name for f in dataclasses.fields(PhoneCamera)}
    assert fields == {"noise_sigma_left", "noise_sigma_right", "gain_jitter", "gamma_jitter",
                      "color_cast", "vertical_shift_px", "rotation_deg", "blur_sigma_left",
                      "blur_sigma_right", "jpeg_quality"}
    clean = PhoneCamera.clean()
    assert all(getattr(clean, name) in (0.0, None) for name in fields)
    with pytest.raises(ValueError, match="noise_sigma_left"):
        PhoneCamera(noise_sigma_left=-1.0)
    with pytest.raises(ValueError, match="jpeg_quality"):
        PhoneCamera(jpeg_quality=0)
    with pytest.raises(ValueError, match="camera"):
        PhoneStereo(camera="phone")
