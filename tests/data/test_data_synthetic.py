"""SyntheticStereo: contract, determinism, geometry of the right view, NaN rule, filter."""
import numpy as np
import pytest

from zole.data.render import render_view
from zole.data.synthetic import SyntheticStereo, flyingthings3d_80_threshold

H, W = 64, 96


def test_sample_contract_and_disparity_range():
    dataset = SyntheticStereo(3, H, W, max_disparity=20.0)
    for index in range(3):
        sample = dataset[index]
        assert sample["left"].shape == sample["right"].shape == (H, W, 3)
        assert sample["left"].dtype == sample["right"].dtype == np.uint8
        assert sample["disp"].dtype == np.float32 and sample["disp"].shape == (H, W)
        assert sample["domain"] == "synthetic" and sample["name"] == f"synthetic/train/{index:06d}"
        finite = sample["disp"][np.isfinite(sample["disp"])]
        assert finite.size > 0.8 * H * W
        assert finite.min() >= 0.0 and finite.max() <= 20.0 + 1e-4
        assert sample["left"].std() > 10  # textured, not blank
        # sub-pixel disparities, not integers
        assert np.abs(finite - np.round(finite)).mean() > 0.1


def test_deterministic_alone_or_in_a_loop_and_splits_differ():
    looped = SyntheticStereo(4, H, W, seed=3)
    pairs = [looped[i] for i in range(4)]
    alone = SyntheticStereo(4, H, W, seed=3)[2]
    for key in ("left", "right", "disp"):
        np.testing.assert_array_equal(alone[key], pairs[2][key])
    other_seed = SyntheticStereo(4, H, W, seed=4)[2]
    test_split = SyntheticStereo(4, H, W, seed=3, split="test")[2]
    assert not np.array_equal(other_seed["left"], alone["left"])
    assert not np.array_equal(test_split["left"], alone["left"])
    assert not np.array_equal(pairs[1]["left"], pairs[2]["left"])


@pytest.mark.parametrize("seed", [0, 1])
def test_right_view_matches_left_at_x_minus_d(seed, match_error):
    """Non-occluded valid pixels: left colour = right colour at x - d (bilinear), far better
    than at x - d + 3."""
    dataset = SyntheticStereo(3, H, W, seed=seed, nan_occluded=True)
    for index in range(3):
        sample = dataset[index]
        at_match = match_error(sample["left"], sample["right"], sample["disp"])
        shifted = match_error(sample["left"], sample["right"], sample["disp"], shift=3.0)
        assert at_match < 4.0, at_match
        assert at_match < 0.25 * shifted, (at_match, shifted)


def test_nan_rule():
    dataset = SyntheticStereo(2, H, W, seed=5, max_disparity=30.0)
    occluding = SyntheticStereo(2, H, W, seed=5, max_disparity=30.0, nan_occluded=True)
    xs = np.arange(W)[None, :]
    for index in range(2):
        pair = dataset.render(index, with_occlusion=True)
        disp = dataset[index]["disp"]
        # default rule: NaN exactly where the match x - d leaves the right image
        np.testing.assert_array_equal(np.isnan(disp), xs - pair.disp < 0)
        assert np.isnan(disp[:, 0]).all() and np.isnan(disp).mean() < 0.3
        np.testing.assert_array_equal(disp[~np.isnan(disp)], pair.disp[~np.isnan(disp)])
        # nan_occluded: also NaN where a nearer surface hides the point in the right view,
        # compared with a simpler estimate from the rendered right-view disparity
        np.testing.assert_array_equal(np.isnan(occluding[index]["disp"]),
                                      pair.out_of_frame | pair.occluded)
        layers = occluding.scene(index)[1]
        right_disp = render_view(layers, H, W, "right", with_colour=False)[1]
        match = np.clip(np.round(xs - pair.disp).astype(int), 0, W - 1)
        hidden = np.take_along_axis(right_disp, match, axis=1) > pair.disp + 0.5
        check = ~pair.out_of_frame
        agreement = (hidden[check] == pair.occluded[check]).mean()
        assert pair.occluded.any() and agreement > 0.97, agreement


def test_max_disparity_filter_is_a_deterministic_filter():
    threshold = flyingthings3d_80_threshold(W)
    assert threshold == pytest.approx(10.0)
    unfiltered = SyntheticStereo(12, H, W)
    filtered = SyntheticStereo(12, H, W, max_disparity_filter="ft3d80")
    maxima = [np.nanmax(unfiltered[i]["disp"]) for i in range(12)]
    assert max(maxima) > threshold  # the filter has something to remove
    for index in range(4):
        disp = filtered[index]["disp"]
        assert np.nanmax(disp) <= threshold
        attempt, _ = filtered.scene(index)
        if attempt == 0:  # the first candidate passed: same scene as without the filter
            np.testing.assert_array_equal(disp, unfiltered[index]["disp"])
    again = SyntheticStereo(12, H, W, max_disparity_filter=threshold)[3]
    np.testing.assert_array_equal(again["left"], filtered[3]["left"])


def test_bad_arguments():
    with pytest.raises(ValueError, match="split"):
        SyntheticStereo(2, H, W, split="val")
    with pytest.raises(ValueError, match="max_disparity_filter"):
        SyntheticStereo(2, H, W, max_disparity_filter=-1)
    with pytest.raises(IndexError):
        SyntheticStereo(2, H, W)[2]
    with pytest.raises(ValueError, match="no scene"):
        SyntheticStereo(2, H, W, max_disparity_filter=0.01, max_attempts=3)[0]


def test_default_domain_is_spread_over_a_quarter_of_the_width():
    """FlyingThings3D-like spread at the default size: no 8-px band holds most pixels, the
    background is not pinned near zero and large disparities occur."""
    from zole.data.statistics import disparity_histogram
    dataset = SyntheticStereo(6, 160, 160, split="test")
    assert dataset.max_disparity == 40.0  # a quarter of the width
    maps = [dataset.render(i, with_occlusion=False) for i in range(6)]
    histogram = disparity_histogram((m.disp for m in maps), np.arange(0, 41, 4))
    assert histogram.share.max() < 0.4, histogram.share
    assert histogram.share[5:].sum() > 0.2, histogram.share  # >= half the range: a fifth
    backgrounds = [float(np.median(m.disp)) for m in maps]
    assert max(backgrounds) > 8.0


def test_scenes_have_thin_small_and_curved_objects():
    dataset = SyntheticStereo(4, 320, 320, split="test")
    layers = [layer for i in range(4) for layer in dataset.scene(i)[1][1:]]
    assert len(layers) >= 4 * 25
    assert sum(layer.curved for layer in layers) >= 10
    assert sum(layer.radius < 0.05 * 320 for layer in layers) >= 10
    # thin structures: masks whose filled share of the raster is tiny
    assert sum(float((layer.mask >= 0.5).mean()) < 0.05 for layer in layers) >= 5


@pytest.mark.parametrize("index", [0, 1, 2])
def test_warping_the_right_view_by_the_ground_truth_gives_the_left(index):
    """At the default 320 x 320: pixels visible in both views (NaN-occluded off, edges of
    surfaces eroded away, since a bilinear tap there mixes two surfaces) match closely."""
    import cv2
    sample = SyntheticStereo(3, 320, 320, split="test", nan_occluded=True)[index]
    disp = sample["disp"]
    height, width = disp.shape
    xs = np.arange(width, dtype=np.float32)[None] - np.nan_to_num(disp)
    ys = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width))
    warped = cv2.remap(sample["right"].astype(np.float32), xs.astype(np.float32),
                       np.ascontiguousarray(ys), cv2.INTER_LINEAR)
    visible = cv2.erode(np.isfinite(disp).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    error = np.abs(warped - sample["left"].astype(np.float32)).mean(axis=2)[visible]
    assert visible.mean() > 0.5
    assert np.median(error) < 1.5 and np.percentile(error, 95) < 8.0
    shifted = cv2.remap(sample["right"].astype(np.float32), (xs + 2).astype(np.float32),
                        np.ascontiguousarray(ys), cv2.INTER_LINEAR)
    assert np.median(np.abs(shifted - sample["left"]).mean(axis=2)[visible]) > 3 * np.median(error)
