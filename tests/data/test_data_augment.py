"""RandomCrop, CenterCrop and the paper's SyntheticAugment: correctness and reproducibility."""
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from zole.data import (CenterCrop, RandomCrop, SyntheticAugment, SyntheticStereo,
                       collate_stereo, make_sample)
from zole.data.augment import PAPER_BRIGHTNESS_FACTORS, PAPER_NOISE_SIGMAS


class CoordinateStereo(Dataset):
    """Pairs whose pixels encode their own coordinates (left: row, column; right: 255 - ...)
    and whose disparity encodes the column, so any crop can be located exactly."""

    def __init__(self, count=6, height=20, width=30, value=None):
        self.count, self.height, self.width, self.value = count, height, width, value

    def __len__(self):
        return self.count

    def __getitem__(self, index):
        rows, cols = np.mgrid[0:self.height, 0:self.width]
        if self.value is None:
            left = np.stack([rows, cols, np.full_like(rows, index)], axis=2).astype(np.uint8)
        else:
            left = np.full((self.height, self.width, 3), self.value, np.uint8)
        return make_sample(left, 255 - left, cols.astype(np.float32) + 0.5, f"pair{index}",
                           "synthetic")


def test_random_crop_takes_the_same_window_everywhere():
    cropped = RandomCrop(CoordinateStereo(), (8, 12), seed=1)
    tops_lefts = set()
    for index in range(len(cropped)):
        sample = cropped[index]
        assert sample["left"].shape == (8, 12, 3) and sample["disp"].shape == (8, 12)
        top, left = int(sample["left"][0, 0, 0]), int(sample["left"][0, 0, 1])
        tops_lefts.add((top, left))
        np.testing.assert_array_equal(sample["left"][:, :, 0], np.arange(top, top + 8)[:, None]
                                      + np.zeros((1, 12), int))
        np.testing.assert_array_equal(sample["right"], 255 - sample["left"])
        np.testing.assert_array_equal(sample["disp"][0], np.arange(left, left + 12) + 0.5)
        assert 0 <= top <= 12 and 0 <= left <= 18
    assert len(tops_lefts) > 1  # random, not fixed


def _windows(dataset):
    """(top, left) of the crop of every sample, read from the coordinate-coded pixels."""
    return [tuple(dataset[i]["left"][0, 0, :2]) for i in range(len(dataset))]


def test_random_crop_reproducible_per_seed_index_epoch():
    a = RandomCrop(CoordinateStereo(), (8, 12), seed=1)
    b = RandomCrop(CoordinateStereo(), (8, 12), seed=1)
    np.testing.assert_array_equal(a[3]["left"], b[3]["left"])
    first = _windows(a)
    a.set_epoch(1)
    assert _windows(a) != first
    a.set_epoch(0)
    assert _windows(a) == first
    assert _windows(RandomCrop(CoordinateStereo(), (8, 12), seed=2)) != first


def test_center_crop_and_size_errors():
    sample = CenterCrop(CoordinateStereo(height=21, width=30), (8, 11))[0]
    assert (int(sample["left"][0, 0, 0]), int(sample["left"][0, 0, 1])) == (6, 9)
    with pytest.raises(ValueError, match=r"pair0.*cannot crop 25x12 from a 20x30"):
        RandomCrop(CoordinateStereo(), (25, 12))[0]
    with pytest.raises(ValueError, match="crop size"):
        CenterCrop(CoordinateStereo(), (0, 5))


def test_augment_draws_paper_values_per_view_and_channel():
    """On a flat grey pair the mean of each channel reveals its brightness factor and the
    spread its noise sigma; both must come from the paper's sets, drawn per view."""
    augmented = SyntheticAugment(CoordinateStereo(count=40, height=48, width=48, value=100),
                                 seed=0)
    sigmas, factors, same_view = set(), set(), 0
    for index in range(len(augmented)):
        sample = augmented[index]
        assert sample["left"].dtype == np.uint8
        np.testing.assert_array_equal(sample["disp"], CoordinateStereo(40, 48, 48)[index]["disp"])
        views = []
        for view, base in (("left", 100.0), ("right", 155.0)):
            pixels = sample[view].astype(np.float64)
            channel_factors = pixels.mean((0, 1)) / base
            nearest = [min(PAPER_BRIGHTNESS_FACTORS, key=lambda f: abs(f - c))
                       for c in channel_factors]
            np.testing.assert_allclose(channel_factors, nearest, atol=0.015)
            sigma = (pixels - pixels.mean((0, 1))).std()
            nearest_sigma = min(PAPER_NOISE_SIGMAS, key=lambda s: abs(s - sigma))
            assert abs(sigma - nearest_sigma) < 1.0, sigma
            factors.update(nearest)
            sigmas.add(nearest_sigma)
            views.append((tuple(nearest), nearest_sigma))
        same_view += views[0] == views[1]
    assert sigmas == set(PAPER_NOISE_SIGMAS) and factors == set(PAPER_BRIGHTNESS_FACTORS)
    assert same_view < 10  # the two views are augmented independently


def test_augment_reproducible_and_varies_per_epoch():
    base = CoordinateStereo(value=120)
    a, b = SyntheticAugment(base, seed=4), SyntheticAugment(base, seed=4)
    np.testing.assert_array_equal(a[2]["left"], b[2]["left"])
    a.set_epoch(3)
    assert not np.array_equal(a[2]["left"], b[2]["left"])
    b.set_epoch(3)
    np.testing.assert_array_equal(a[2]["right"], b[2]["right"])


def test_identical_batches_whatever_the_number_of_workers():
    dataset = RandomCrop(SyntheticAugment(SyntheticStereo(8, 40, 56), seed=7), (32, 48), seed=7)
    dataset.set_epoch(2)
    assert dataset.dataset.epoch == 2  # set_epoch reaches the wrapped augmentation

    def batches(workers):
        loader = DataLoader(dataset, batch_size=3, shuffle=False, num_workers=workers,
                            collate_fn=collate_stereo)
        return list(loader)

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == 3
    for one, two in zip(serial, parallel):
        assert one["names"] == two["names"]
        for key in ("left", "right", "disp"):
            assert torch.equal(one[key].nan_to_num(-1), two[key].nan_to_num(-1))


def test_rescale_resizes_the_views_as_the_deploy_pipeline_and_the_disparity_in_pixels():
    from zole.data import Rescale
    from zole.zoom import resample
    dataset = CoordinateStereo(count=2, height=20, width=30)
    sample, scaled = dataset[1], Rescale(dataset, 1.5)[1]
    assert scaled["left"].shape == (30, 45, 3) and scaled["left"].dtype == np.uint8
    expected = resample(sample["left"].transpose(2, 0, 1).astype(np.float32), (30, 45))
    assert np.array_equal(scaled["left"], np.clip(np.rint(expected.transpose(1, 2, 0)), 0, 255))
    # a constant disparity of 2 px stays constant and becomes 3 px at 1.5 x
    flat = make_sample(sample["left"], sample["right"], np.full((20, 30), 2.0, np.float32), "flat", "target")
    assert np.allclose(Rescale([flat], 1.5)[0]["disp"], 3.0)
    no_truth = make_sample(sample["left"], sample["right"], None, "hidden", "target")
    assert Rescale([no_truth], 0.5)[0]["disp"] is None and Rescale([no_truth], 0.5)[0]["left"].shape == (10, 15, 3)
    same = Rescale(dataset, 1.0)[1]  # factor 1: every array as it was
    assert all(np.array_equal(same[k], sample[k], equal_nan=True) for k in ("left", "right", "disp"))
    assert len(Rescale(dataset, 2.0)) == 2
    with pytest.raises(ValueError, match="factor must be > 0"):
        Rescale(dataset, 0.0)
