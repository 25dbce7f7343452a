"""zole.metrics: disparity errors on hand-made maps, warping and SSIM against independent loops."""
import math

import numpy as np
import pytest
import torch

from zole.metrics import (D1_RELATIVE, SSIM_K1, SSIM_K2, SSIM_SIGMA, SSIM_WINDOW, d1_error,
                          disparity_metrics, epe, n_pixel_error, photometric_metrics, psnr,
                          ssim, ssim_map, warp_right_to_left)

NAN = float("nan")
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


# -- disparity metrics -----------------------------------------------------------------------
# err:     0.5   5 (= 5% of 100: D1-correct)   5.5   -   |   4   2.9   4 (= 5% of 80)   3.5   3
GT = np.array([[10.0, 100.0, 100.0, NAN, 30.0],
               [1.0, 50.0, 80.0, 20.0, NAN]])
PRED = np.array([[10.5, 105.0, 105.5, 7.0, 33.0],
                 [5.0, 52.9, 84.0, 23.5, 1.0]])
ERRORS = [0.5, 5.0, 5.5, 3.0, 4.0, 2.9, 4.0, 3.5]          # the 8 valid pixels


def test_hand_made_errors_with_nan_ground_truth():
    assert epe(PRED, GT) == pytest.approx(sum(ERRORS) / 8, abs=1e-12)
    # > 3 strictly: 5, 5.5, 4, 4, 3.5 (3.0 and 2.9 are not errors)
    assert n_pixel_error(PRED, GT) == pytest.approx(5 / 8, abs=1e-12)
    assert n_pixel_error(PRED, GT, n=1.0) == pytest.approx(7 / 8, abs=1e-12)
    # D1: 5.5 at 100, 4 at 1, 3.5 at 20; 5 at 100 and 4 at 80 sit exactly on the 5% boundary
    assert d1_error(PRED, GT) == pytest.approx(3 / 8, abs=1e-12)
    metrics = disparity_metrics(PRED, GT)
    assert set(metrics) == {"epe", "3px", "d1", "valid_fraction"}
    assert metrics["epe"] == pytest.approx(sum(ERRORS) / 8, abs=1e-12)
    assert metrics["3px"] == pytest.approx(5 / 8, abs=1e-12)
    assert metrics["d1"] == pytest.approx(3 / 8, abs=1e-12)
    assert metrics["valid_fraction"] == pytest.approx(8 / 10, abs=1e-12)
    assert all(isinstance(v, float) for v in metrics.values())


def test_d1_five_percent_boundary():
    gt = np.full((1, 4), 100.0)
    pred = gt + np.array([[5.0, 5.0 + 1e-9, 3.0 + 1e-9, -6.0]])
    # 5 == 5% of 100: correct; just above: wrong; > 3 px but < 5%: correct; |-6| > both: wrong
    assert d1_error(pred, gt) == pytest.approx(2 / 4)
    assert D1_RELATIVE == 0.05
    # below 60 px the absolute 3-px threshold is the binding one
    assert d1_error(np.array([[23.01, 22.99]]), np.array([[20.0, 20.0]])) == pytest.approx(0.5)


def test_explicit_mask_and_per_image_mean():
    mask = np.ones_like(GT, dtype=bool)
    mask[0, :3] = False                        # drops errors 0.5, 5, 5.5
    kept = [3.0, 4.0, 2.9, 4.0, 3.5]
    assert epe(PRED, GT, mask=mask) == pytest.approx(sum(kept) / 5, abs=1e-12)
    assert disparity_metrics(PRED, GT, mask=mask)["valid_fraction"] == pytest.approx(0.5)
    # Two images with 1 and 3 valid pixels: pooled 4-pixel mean vs mean of the image means.
    gt = np.array([[[0.0, NAN, NAN]], [[0.0, 0.0, 0.0]]])
    pred = np.array([[[8.0, 0.0, 0.0]], [[0.0, 4.0, 0.0]]])
    assert epe(pred, gt) == pytest.approx(12 / 4)
    assert epe(pred, gt, per_image=True) == pytest.approx((8 + 4 / 3) / 2)
    assert n_pixel_error(pred, gt, per_image=True) == pytest.approx((1 + 1 / 3) / 2)
    # an image with no valid pixel is left out of the per-image mean
    gt[0] = NAN
    assert epe(pred, gt, per_image=True) == pytest.approx(4 / 3)


def test_no_valid_pixel_is_nan_not_zero():
    gt = np.full((3, 4), NAN)
    metrics = disparity_metrics(np.zeros((3, 4)), gt)
    assert math.isnan(metrics["epe"]) and math.isnan(metrics["3px"]) and math.isnan(metrics["d1"])
    assert metrics["valid_fraction"] == 0.0
    assert math.isnan(epe(np.zeros((3, 4)), np.zeros((3, 4)), mask=np.zeros((3, 4)),
                          per_image=True))


def test_non_finite_prediction_counts_as_wrong():
    gt = np.array([[1.0, 1.0]])
    pred = np.array([[NAN, 1.0]])
    assert n_pixel_error(pred, gt) == pytest.approx(0.5)
    assert d1_error(pred, gt) == pytest.approx(0.5)
    assert math.isnan(epe(pred, gt))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_numpy_and_torch_layouts_agree(device, dtype):
    rng = np.random.default_rng(0)
    gt = rng.uniform(0, 80, (3, 16, 20)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.2] = NAN
    pred = gt + rng.normal(0, 4, gt.shape).astype(np.float32)
    mask = rng.random(gt.shape) < 0.7
    reference = disparity_metrics(pred, gt, mask=mask)
    assert 0.1 < reference["3px"] < 0.9 and 0.5 < reference["epe"] < 10   # non-trivial
    for channel_dim in (False, True):                              # B x H x W, B x 1 x H x W
        tensors = [torch.from_numpy(a).to(device) for a in (pred, gt, mask)]
        tensors = [t.unsqueeze(1) if channel_dim else t for t in tensors]
        result = disparity_metrics(tensors[0].to(dtype), tensors[1].to(dtype), mask=tensors[2])
        assert result == pytest.approx(reference, rel=1e-9, abs=1e-12)
    per_image = disparity_metrics(pred, gt, mask=mask, per_image=True)
    singles = [disparity_metrics(pred[i], gt[i], mask=mask[i]) for i in range(3)]
    for key in ("epe", "3px", "d1"):
        assert per_image[key] == pytest.approx(np.mean([s[key] for s in singles]), rel=1e-12)


def test_disparity_shape_errors():
    with pytest.raises(ValueError, match="pred 1x2x5 and gt 1x2x4"):
        epe(np.zeros((2, 5)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="mask"):
        epe(PRED, GT, mask=np.ones((2, 4)))
    with pytest.raises(ValueError, match="N x 1 x H x W"):
        epe(torch.zeros(1, 2, 3, 4), torch.zeros(1, 2, 3, 4))


# -- warping ---------------------------------------------------------------------------------
def warp_loop(right: np.ndarray, disp: np.ndarray):
    """Independent reference: np.interp along each row (it clamps to the end values outside)."""
    h, w, c = right.shape
    out = np.empty((h, w, c))
    columns = np.arange(w, dtype=np.float64)
    for y in range(h):
        source = columns - disp[y]
        for ch in range(c):
            out[y, :, ch] = np.interp(source, columns, right[y, :, ch].astype(np.float64))
    inside = (columns - disp >= 0) & (columns - disp <= w - 1)
    return out, inside


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_integer_shift_is_a_column_shift(device, dtype):
    rng = np.random.default_rng(1)
    right = torch.tensor(rng.uniform(0, 255, (2, 3, 5, 12)), dtype=dtype, device=device)
    disp = torch.full((2, 1, 5, 12), 3.0, dtype=dtype, device=device)
    left, mask = warp_right_to_left(right, disp, return_mask=True)
    assert left.dtype == dtype and left.shape == right.shape and mask.shape == (2, 1, 5, 12)
    torch.testing.assert_close(left[..., 3:], right[..., :-3], rtol=0, atol=1e-4)
    # out of the image: invalid, border-clamped value right(0)
    assert not mask[..., :3].any() and mask[..., 3:].all()
    torch.testing.assert_close(left[..., :3], right[..., :1].expand(-1, -1, -1, 3))
    assert torch.equal(warp_right_to_left(right, disp[:, 0]), left)      # B x H x W disparity


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_subpixel_warp_matches_loop(device, dtype):
    rng = np.random.default_rng(2)
    right = rng.uniform(0, 255, (2, 7, 15, 3))
    disp = rng.uniform(-2, 6, (2, 7, 15))
    right_t = torch.tensor(right, dtype=dtype, device=device).permute(0, 3, 1, 2)
    disp_t = torch.tensor(disp, dtype=dtype, device=device).unsqueeze(1)
    left, mask = warp_right_to_left(right_t, disp_t, return_mask=True)
    tolerance = 1e-3 if dtype == torch.float32 else 1e-9
    for b in range(2):
        expected, inside = warp_loop(right[b], disp[b])
        np.testing.assert_allclose(left[b].permute(1, 2, 0).cpu().numpy(), expected, atol=tolerance)
        np.testing.assert_array_equal(mask[b, 0].cpu().numpy(), inside)
    assert 0.3 < mask.float().mean() < 0.95                              # both kinds present


def test_mask_at_the_border():
    w = 6
    right = np.arange(w, dtype=np.float64)[None, :, None] * 10.0          # value = 10 x column
    # x - d: 0 (inside), -0.01 (outside), 2.5, 3, 5 (= W - 1, inside), 5.01 (outside)
    disp = np.array([[0.0, 1.01, -0.5, 0.0, -1.0, -0.01]])
    left, mask = warp_right_to_left(right, disp, return_mask=True)
    np.testing.assert_array_equal(mask, [[True, False, True, True, True, False]])
    np.testing.assert_allclose(left[0, :, 0], [0.0, 0.0, 25.0, 30.0, 50.0, 50.0], atol=1e-5)


def test_numpy_convenience_matches_torch():
    rng = np.random.default_rng(3)
    right = rng.integers(0, 256, (9, 13, 3), dtype=np.uint8)
    disp = rng.uniform(0, 4, (9, 13)).astype(np.float32)
    left, mask = warp_right_to_left(right, disp, return_mask=True)
    assert left.dtype == np.float32 and left.shape == (9, 13, 3) and mask.shape == (9, 13)
    expected, inside = warp_loop(right, disp.astype(np.float64))
    np.testing.assert_allclose(left, expected, atol=1e-3)
    np.testing.assert_array_equal(mask, inside)
    via_torch = warp_right_to_left(torch.from_numpy(right).permute(2, 0, 1)[None].float(),
                                   torch.from_numpy(disp)[None, None])
    np.testing.assert_allclose(left, via_torch[0].permute(1, 2, 0).numpy(), atol=1e-4)
    gray = warp_right_to_left(right[..., 1], disp)                       # H x W gray
    np.testing.assert_allclose(gray, left[..., 1], atol=1e-4)


def test_warp_is_differentiable():
    rng = np.random.default_rng(4)
    right = torch.tensor(rng.uniform(0, 255, (1, 2, 3, 8)), requires_grad=True)
    # fractional parts kept away from the kinks at integer x - d; sources inside the image
    shape = (1, 1, 3, 8)
    disp = torch.tensor(np.floor(rng.uniform(0, 3, shape)) + 0.3 + 0.4 * rng.random(shape))
    disp[..., :4] = 0.5
    disp.requires_grad_(True)
    assert torch.autograd.gradcheck(warp_right_to_left, (right, disp))


def test_warp_input_errors():
    with pytest.raises(ValueError, match="disp 1x4x6 .* right 1x3x4x5"):
        warp_right_to_left(torch.zeros(1, 3, 4, 5), torch.zeros(1, 1, 4, 6))
    with pytest.raises(ValueError, match="non-finite"):
        warp_right_to_left(np.zeros((4, 5, 3)), np.full((4, 5), NAN))
    with pytest.raises(ValueError, match="both"):
        warp_right_to_left(np.zeros((4, 5, 3)), torch.zeros(4, 5))


# -- PSNR ------------------------------------------------------------------------------------
def test_psnr_known_mse():
    rng = np.random.default_rng(5)
    ref = rng.uniform(20, 230, (8, 10, 3))
    signs = np.where(rng.random(ref.shape) < 0.5, -1.0, 1.0)
    img = ref + 4.0 * signs                                              # MSE exactly 16
    expected = 10 * math.log10(255.0 ** 2 / 16.0)
    assert psnr(img, ref) == pytest.approx(expected, abs=1e-9)
    assert psnr(img, ref, peak=1.0) == pytest.approx(10 * math.log10(1 / 16), abs=1e-9)
    assert psnr(ref, ref) == math.inf
    # mask: errors only where masked out -> inf; 1/4 of the masked pixels off by 8 -> MSE 16
    mask = np.zeros((8, 10), dtype=bool)
    mask[:4] = True
    img = ref.copy()
    img[4:] += 50.0
    assert psnr(img, ref, mask=mask) == math.inf
    img[0, :, :] += 8.0                                                  # 10 of 40 masked pixels
    assert psnr(img, ref, mask=mask) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("device", DEVICES)
def test_psnr_batch_is_mean_of_images(device):
    ref = torch.full((3, 3, 6, 7), 100.0, device=device)
    img = ref + torch.tensor([1.0, 2.0, 4.0], device=device).view(3, 1, 1, 1)
    per = [10 * math.log10(255.0 ** 2 / e ** 2) for e in (1.0, 2.0, 4.0)]
    assert psnr(img, ref, reduction="none") == pytest.approx(per)
    assert psnr(img, ref) == pytest.approx(np.mean(per))
    assert psnr(img.double(), ref.double()) == pytest.approx(np.mean(per))
    mask = torch.ones(3, 1, 6, 7, dtype=torch.bool, device=device)
    mask[2] = False                                                      # empty: left out
    assert psnr(img, ref, mask=mask) == pytest.approx(np.mean(per[:2]))
    with pytest.raises(ValueError, match="reduction"):
        psnr(img, ref, reduction="sum")
    with pytest.raises(ValueError, match="img 3x3x6x7 and ref 3x3x6x6"):
        psnr(img, ref[..., :6])


# -- SSIM ------------------------------------------------------------------------------------
def ssim_loop(x: np.ndarray, y: np.ndarray, centre_mask=None) -> float:
    """Independent reference, straight from Wang et al. 2004: one 11 x 11 window at a time, 2-D
    Gaussian weights, centred moments; mean over channels and window positions."""
    r = SSIM_WINDOW // 2
    u = np.arange(-r, r + 1, dtype=np.float64)
    weights = np.exp(-(u[:, None] ** 2 + u[None, :] ** 2) / (2 * SSIM_SIGMA ** 2))
    weights /= weights.sum()
    c1, c2 = (SSIM_K1 * 255) ** 2, (SSIM_K2 * 255) ** 2
    h, w, channels = x.shape
    values = []
    for i in range(r, h - r):
        for j in range(r, w - r):
            if centre_mask is not None and not centre_mask[i, j]:
                continue
            per_channel = []
            for c in range(channels):
                a = x[i - r:i + r + 1, j - r:j + r + 1, c].astype(np.float64)
                b = y[i - r:i + r + 1, j - r:j + r + 1, c].astype(np.float64)
                mu_a, mu_b = (weights * a).sum(), (weights * b).sum()
                var_a = (weights * (a - mu_a) ** 2).sum()
                var_b = (weights * (b - mu_b) ** 2).sum()
                cov = (weights * (a - mu_a) * (b - mu_b)).sum()
                per_channel.append((2 * mu_a * mu_b + c1) * (2 * cov + c2)
                                   / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2)))
            values.append(np.mean(per_channel))
    return float(np.mean(values))


def _noisy_pair(seed, shape=(24, 24, 3), sigma=20.0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 255, (shape[0] // 4, shape[1] // 4, shape[2]))
    x = np.clip(np.kron(base, np.ones((4, 4, 1))) + rng.normal(0, 10, shape), 0, 255)
    return x, np.clip(x + rng.normal(0, sigma, shape), 0, 255)


def test_ssim_matches_window_loop():
    x, y = _noisy_pair(6)
    expected = ssim_loop(x, y)
    assert 0.3 < expected < 0.95                                         # non-trivial
    assert abs(ssim(x, y) - expected) < 1e-6
    rng = np.random.default_rng(7)
    mask = rng.random((24, 24)) < 0.5
    assert abs(ssim(x, y, mask=mask) - ssim_loop(x, y, centre_mask=mask)) < 1e-6
    assert abs(ssim(x, y, mask=mask) - expected) > 1e-4                  # the mask mattered
    assert ssim_map(x, y).shape == (1, 3, 14, 14)


@pytest.mark.parametrize("device", DEVICES)
def test_ssim_torch_batch_and_dtypes(device):
    pairs = [_noisy_pair(seed, shape=(16, 20, 3)) for seed in (8, 9)]
    expected = [ssim_loop(x, y) for x, y in pairs]
    x64, y64 = (torch.tensor(np.stack(side), device=device).permute(0, 3, 1, 2)
                for side in zip(*pairs))                                 # B x 3 x H x W
    for dtype, tolerance in ((torch.float64, 1e-9), (torch.float32, 1e-6)):
        x, y = x64.to(dtype), y64.to(dtype)
        assert ssim(x, y, reduction="none") == pytest.approx(expected, abs=tolerance)
        assert ssim(x, y) == pytest.approx(np.mean(expected), abs=tolerance)


def test_ssim_properties():
    x, y = _noisy_pair(10)
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-12)
    assert ssim(x, y) == pytest.approx(ssim(y, x), abs=1e-12)
    rng = np.random.default_rng(11)
    scores = [ssim(x, x + rng.normal(0, sigma, x.shape)) for sigma in (2, 8, 32)]
    assert scores[0] > scores[1] > scores[2]
    # BGR: mean of the per-channel SSIMs; gray H x W accepted
    channels = [ssim(x[..., c], y[..., c]) for c in range(3)]
    assert ssim(x, y) == pytest.approx(np.mean(channels), abs=1e-12)
    assert ssim(x[..., 0], y[..., 0]) == pytest.approx(ssim_loop(x[..., :1], y[..., :1]), abs=1e-6)
    with pytest.raises(ValueError, match="11x11"):
        ssim(np.zeros((10, 30)), np.zeros((10, 30)))


def test_ssim_constant_offset_is_analytic():
    # Constant a against a + c: both variances and the covariance vanish, so only the
    # luminance term remains: (2 a (a + c) + C1) / (a^2 + (a + c)^2 + C1).
    a, c = 100.0, 30.0
    c1 = (SSIM_K1 * 255) ** 2
    expected = (2 * a * (a + c) + c1) / (a ** 2 + (a + c) ** 2 + c1)
    x = np.full((20, 17, 3), a)
    assert ssim(x, x + c) == pytest.approx(expected, abs=1e-12)
    assert expected < 0.97


# -- photometric validation ------------------------------------------------------------------
def test_photometric_metrics_of_a_true_shift():
    rng = np.random.default_rng(12)
    h, w, shift = 20, 32, 8
    right = rng.uniform(0, 255, (h, w, 3))
    left = np.empty_like(right)
    left[:, shift:] = right[:, :-shift]
    left[:, :shift] = rng.uniform(0, 255, (h, shift, 3))                # content right cannot see
    disp = np.full((h, w), float(shift))
    masked = photometric_metrics(left, right, disp)
    assert masked["psnr"] == math.inf
    assert masked["valid_fraction"] == pytest.approx((w - shift) / w)
    # SSIM keeps windows CENTRED inside: those near the border still see the unseen columns.
    synthesized, inside = warp_right_to_left(right, disp, return_mask=True)
    assert masked["ssim"] == pytest.approx(ssim_loop(synthesized, left, centre_mask=inside),
                                           abs=1e-6)
    unmasked = photometric_metrics(left, right, disp, use_mask=False)
    assert 10 < unmasked["psnr"] < 40 and unmasked["ssim"] < masked["ssim"] < 1.0
    wrong = photometric_metrics(left, right, disp + 1.5)
    assert wrong["psnr"] < 20 and wrong["ssim"] < 0.5
    # torch batch = mean of the per-image numpy values
    lefts = torch.tensor(np.stack([left, left])).permute(0, 3, 1, 2)
    rights = torch.tensor(np.stack([right, right])).permute(0, 3, 1, 2)
    batch = photometric_metrics(lefts, rights,
                                torch.tensor(np.stack([disp, disp + 1.5]))[:, None].float())
    assert batch["psnr"] == math.inf                                     # inf in the mean
    pair = photometric_metrics(lefts, rights,
                               torch.tensor(np.stack([disp + 0.5, disp + 1.5]))[:, None])
    half = photometric_metrics(left, right, disp + 0.5)
    assert pair["psnr"] == pytest.approx((half["psnr"] + wrong["psnr"]) / 2, abs=1e-9)
    assert pair["ssim"] == pytest.approx((half["ssim"] + wrong["ssim"]) / 2, abs=1e-9)


def test_evaluate_reports_each_pairs_share_of_the_pooled_epe():
    from zole.data.sample import make_sample
    from zole.evaluation import evaluate

    rng = np.random.default_rng(0)
    image = lambda: rng.integers(0, 256, (16, 20, 3), dtype=np.uint8)  # noqa: E731
    truths = [np.full((16, 20), 2.0, np.float32), np.full((16, 20), 6.0, np.float32)]
    truths[1][:8] = np.nan  # half of the second pair invalid
    dataset = [make_sample(image(), image(), truth, f"p{i}", "target")
               for i, truth in enumerate(truths)]
    predict = lambda left, right: torch.full((left.shape[0], 1, 16, 20), 3.0)  # noqa: E731
    seen = {}
    result = evaluate(predict, dataset, batch_size=2,
                      on_pair_error=lambda index, epe_sum, count: seen.update({index: (epe_sum, count)}))
    assert seen == {0: (pytest.approx(320.0), 320), 1: (pytest.approx(480.0), 160)}
    assert result["epe"] == pytest.approx(800.0 / 480)  # the rows pooled
