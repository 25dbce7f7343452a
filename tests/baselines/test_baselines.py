"""zole.baselines: AD-Census (against slow loops and a known scene), OpenCV SGBM, the
left-right check, the background fill and the batch predictors."""
import cv2
import numpy as np
import pytest
import torch

from zole.baselines import (ad_census_disparity, baseline_predictor, fill_background,
                            left_right_consistency, sgbm_disparity)
from zole.baselines.ad_census import (MAX_RAW_COST, ad_census_cost, census_transform,
                                      census_transform_reference, scanline_optimisation,
                                      scanline_reference)
from zole.data import SyntheticStereo
from zole.data.render import to_uint8

MAX_DISPARITY = 32


@pytest.fixture(scope="module")
def scenes():
    """Two 128 x 128 synthetic pairs with many objects, rendered with their occlusion masks:
    (left, right, ground truth with NaN out of frame, occluded)."""
    dataset = SyntheticStereo(2, 128, 128, max_disparity=MAX_DISPARITY, seed=3, split="test",
                              num_objects=(10, 20))
    pairs = []
    for index in range(2):
        render = dataset.render(index, with_occlusion=True)
        truth = render.disp.copy()
        truth[render.out_of_frame] = np.nan
        pairs.append((to_uint8(render.left), to_uint8(render.right), truth, render.occluded))
    return pairs


def _constant_guess_epe(truth, where):
    """EPE of the best constant disparity under L1 (the median), over ``where``."""
    return float(np.abs(np.median(truth[where]) - truth[where]).mean())


def test_ad_census_beats_a_constant_guess_and_is_confident_where_visible(scenes):
    for left, right, truth, occluded in scenes:
        disparity, confidence = ad_census_disparity(left, right, max_disparity=MAX_DISPARITY)
        assert disparity.shape == confidence.shape == truth.shape
        assert disparity.dtype == confidence.dtype == np.float32
        assert set(np.unique(confidence)) <= {0.0, 1.0}
        valid = np.isfinite(truth)
        epe = float(np.abs(disparity - truth)[valid].mean())
        assert epe < 0.5 * _constant_guess_epe(truth, valid), epe
        visible, hidden = valid & ~occluded, valid & occluded
        assert hidden.sum() > 100  # the scenes do have occlusions
        assert confidence[visible].mean() > 0.9
        assert confidence[visible].mean() - confidence[hidden].mean() > 0.5
        # where the check passes, the disparity is accurate
        trusted = valid & (confidence > 0)
        assert np.abs(disparity - truth)[trusted].mean() < 0.7 * epe


def test_sgbm_beats_a_constant_guess_and_leaves_occlusions_invalid(scenes):
    for left, right, truth, occluded in scenes:
        raw = sgbm_disparity(left, right, max_disparity=MAX_DISPARITY)
        filled = sgbm_disparity(left, right, max_disparity=MAX_DISPARITY, fill="background")
        valid = np.isfinite(truth)
        matched = valid & np.isfinite(raw)
        assert matched.mean() > 0.5
        assert np.abs(raw - truth)[matched].mean() < 0.5 * _constant_guess_epe(truth, matched)
        assert np.isfinite(filled).all()
        assert np.array_equal(filled[np.isfinite(raw)], raw[np.isfinite(raw)])
        assert np.abs(filled - truth)[valid].mean() < 0.7 * _constant_guess_epe(truth, valid)
        found = np.isfinite(raw)
        assert found[valid & ~occluded].mean() - found[valid & occluded].mean() > 0.1
        # OpenCV's left margin of numDisparities columns has no match
        assert not found[:, :MAX_DISPARITY].any()


def test_left_right_check_catches_inconsistent_maps():
    left = np.full((4, 20), 5.0, np.float32)
    assert left_right_consistency(left, np.full((4, 20), 5.0, np.float32))[:, 5:].all()
    # the match of x < 5 leaves the right image
    assert not left_right_consistency(left, np.full((4, 20), 5.0, np.float32))[:, :5].any()
    assert not left_right_consistency(left, np.full((4, 20), 8.0, np.float32)).any()
    right = np.full((4, 20), 5.0, np.float32)
    right[:, 10] = 6.5  # read by left pixel x = 15 only
    consistent = left_right_consistency(left, right)
    assert not consistent[:, 15].any() and consistent[:, 14].all() and consistent[:, 16].all()
    assert left_right_consistency(left, right, threshold=1.5)[:, 15].all()


def test_ad_census_has_no_confidence_on_an_unrelated_right_view(scenes):
    left, _, _, _ = scenes[0]
    other = to_uint8(SyntheticStereo(1, 128, 128, seed=11, split="train").render(0).right)
    _, confidence = ad_census_disparity(left, other, max_disparity=MAX_DISPARITY)
    _, matched = ad_census_disparity(*scenes[0][:2], max_disparity=MAX_DISPARITY)
    assert confidence.mean() < 0.6 * matched.mean()


@pytest.mark.parametrize("window", [(3, 3), (7, 9), (5, 3)])
def test_census_transform_matches_the_loop_reference(window):
    grey = np.random.default_rng(0).integers(0, 6, (9, 13)).astype(np.int16)  # many ties
    fast = census_transform(grey, window)
    assert np.array_equal(fast, census_transform_reference(grey, window))
    assert fast.any()


def test_raw_cost_matches_the_formula_at_every_entry():
    rng = np.random.default_rng(2)
    left = rng.integers(0, 256, (6, 10, 3)).astype(np.uint8)
    right = rng.integers(0, 256, (6, 10, 3)).astype(np.uint8)
    cost_left, cost_right = ad_census_cost(left, right, max_disparity=4, census_window=(3, 5))
    grey = lambda image: cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.int16)  # noqa: E731
    census_l = census_transform_reference(grey(left), (3, 5))
    census_r = census_transform_reference(grey(right), (3, 5))
    for y in range(6):
        for x in range(10):
            for d in range(4):
                if x - d < 0:
                    assert cost_left[y, x, d] == MAX_RAW_COST
                    continue
                absolute = np.abs(left[y, x].astype(float) - right[y, x - d]).mean()
                hamming = bin(int(census_l[y, x]) ^ int(census_r[y, x - d])).count("1")
                expected = (1 - np.exp(-hamming / 30.0)) + (1 - np.exp(-absolute / 10.0))
                assert cost_left[y, x, d] == pytest.approx(expected, abs=1e-5)
                assert cost_right[y, x - d, d] == cost_left[y, x, d]
    assert (cost_right[:, 10 - 3:, 3] == MAX_RAW_COST).all()


def test_scanline_optimisation_matches_the_loop_reference():
    rng = np.random.default_rng(1)
    cost = rng.random((7, 3, 6)).astype(np.float32)
    p1 = rng.uniform(0.1, 0.5, (7, 3)).astype(np.float32)
    fast = scanline_optimisation(cost, p1, 1.2)
    reference = scanline_reference(cost, p1, 1.2)
    np.testing.assert_allclose(fast, reference, rtol=1e-6, atol=1e-6)
    assert not np.allclose(fast[1:], cost[1:])  # the path term does act
    # a reversed view (the backward paths) gives the path of the reversed copy
    np.testing.assert_allclose(scanline_optimisation(cost[::-1], p1[::-1], 1.2),
                               scanline_reference(cost[::-1].copy(), p1[::-1], 1.2),
                               rtol=1e-6, atol=1e-6)


def test_fill_background_takes_the_smaller_neighbour():
    row = np.array([[np.nan, 4.0, np.nan, np.nan, 9.0, np.nan]], np.float32)
    assert fill_background(row).tolist() == [[4.0, 4.0, 4.0, 4.0, 9.0, 9.0]]
    assert fill_background(np.full((2, 3), np.nan, np.float32)).tolist() == [[0.0] * 3] * 2


@pytest.mark.parametrize("name", ["sgbm", "ad-census"])
def test_baseline_predictor_is_a_batch_predictor(scenes, name):
    lefts = torch.from_numpy(np.stack([s[0] for s in scenes])).permute(0, 3, 1, 2).float()
    rights = torch.from_numpy(np.stack([s[1] for s in scenes])).permute(0, 3, 1, 2).float()
    predicted = baseline_predictor(name, max_disparity=MAX_DISPARITY)(lefts, rights)
    assert predicted.shape == (2, 1, 128, 128) and predicted.dtype == torch.float32
    assert torch.isfinite(predicted).all()
    single = baseline_predictor(name, max_disparity=MAX_DISPARITY)(lefts[1:], rights[1:])
    assert torch.equal(predicted[1:], single)
    assert not torch.equal(predicted[0], predicted[1])


def test_user_errors_name_the_problem():
    image = np.zeros((16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="same size"):
        ad_census_disparity(image, np.zeros((16, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8 H x W x 3"):
        sgbm_disparity(image.astype(np.float32), image)
    with pytest.raises(ValueError, match="max_disparity"):
        ad_census_disparity(image, image, max_disparity=40)
    with pytest.raises(ValueError, match="unknown baseline"):
        baseline_predictor("bm")
    with pytest.raises(ValueError, match="fill"):
        sgbm_disparity(image, image, max_disparity=16, fill="zero")
