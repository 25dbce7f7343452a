"""Downsample: matrix-product path against the window loop, hand-worked cases, the NaN rule."""
from fractions import Fraction

import pytest
import torch

from layers import Downsample, downsample, downsample_reference

NAN = float("nan")

# (H_in, W_in, H_out, W_out): align-corners scales s = (n_in - 1) / (n_out - 1).
CONFIGS = [
    (17, 17, 9, 9),     # s = 2
    (17, 13, 5, 4),     # s = 4 in both
    (13, 13, 5, 5),     # s = 3 (13 -> 5)
    (16, 11, 5, 4),     # non-integer: s = 3.75 and 10 / 3
    (21, 15, 8, 6),     # non-integer, odd sizes: s = 20 / 7, 2.8
    (9, 7, 1, 1),       # a single output pixel (centred tent)
    (7, 10, 3, 1),      # single output column only
    (6, 5, 6, 5),       # same size: identity
]


def _ground_truth(shape, dtype, nan_fraction=0.3, seed=0):
    generator = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=generator, dtype=torch.float64) * 80.0 - 40.0
    x[torch.rand(shape, generator=generator, dtype=torch.float64) < nan_fraction] = NAN
    return x.to(dtype)


def _assert_same(fast, slow, dtype):
    assert fast.shape == slow.shape and fast.dtype == slow.dtype
    assert torch.equal(torch.isnan(fast), torch.isnan(slow)), "NaN masks differ"
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(fast, slow, rtol=tol, atol=tol * 40, equal_nan=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("h_in, w_in, h_out, w_out", CONFIGS)
def test_forward_matches_window_loop(h_in, w_in, h_out, w_out, dtype):
    x = _ground_truth((2, 2, h_in, w_in), dtype, seed=h_in * 100 + w_out)
    fast = downsample(x, h_out, w_out)
    slow = downsample_reference(x, h_out, w_out)
    _assert_same(fast, slow, dtype)
    finite = fast[~torch.isnan(fast)]
    assert finite.numel() > 1 and finite.std() > 0.05, "output is trivial"
    if (h_in, w_in) != (h_out, w_out) and fast.numel() >= 50:
        # Averaging must leave fewer NaN than the 30 % in the input, but not none.
        assert 0.0 < torch.isnan(fast).float().mean() < torch.isnan(x).float().mean()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_non_contiguous_input(dtype):
    base = _ground_truth((2, 3, 15, 19), dtype, seed=7)
    x = base.transpose(2, 3)  # 2 x 3 x 19 x 15, not contiguous
    assert not x.is_contiguous()
    fast = downsample(x, 7, 4)
    _assert_same(fast, downsample_reference(x, 7, 4), dtype)
    torch.testing.assert_close(fast, downsample(x.contiguous(), 7, 4), equal_nan=True, rtol=0, atol=0)


@pytest.mark.parametrize("impl", [downsample, downsample_reference])
def test_hand_computed_3x3_to_2x2(impl):
    # s_x = s_y = (3 - 1) / (2 - 1) = 2, centres 0 and 2, radius ceil(2) = 2.
    # Output (0, 0): tent weights [1, 1/2, 0] per axis, so
    #   w = [[1, .5, 0], [.5, .25, 0], [0, 0, 0]], sum 2.25
    #   out = (1*1 + .5*2 + .5*4 + .25*5) / 2.25 = 5.25 / 2.25 = 7/3
    # and by symmetry (1, 1) = (1.25 + 3 + 4 + 9) / 2.25 = 23/3; (0, 1) = 11/3; (1, 0) = 19/3.
    x = torch.arange(1.0, 10.0, dtype=torch.float64).reshape(1, 1, 3, 3)
    expected = torch.tensor([[7 / 3, 11 / 3], [19 / 3, 23 / 3]], dtype=torch.float64)
    torch.testing.assert_close(impl(x, 2, 2)[0, 0], expected, rtol=0, atol=1e-12)
    # NaN at (0, 0) carries 1 of 2.25 (< half): out(0, 0) = (1 + 2 + 1.25) / 1.25 = 3.4.
    x[0, 0, 0, 0] = NAN
    out = impl(x, 2, 2)[0, 0]
    assert out[0, 0].item() == pytest.approx(3.4, abs=1e-12)
    assert out[1, 1].item() == pytest.approx(23 / 3, abs=1e-12)  # weight 0 there: untouched
    # NaN at (0, 0) and (0, 1): 1.5 of 2.25 (> half) at (0, 0) -> NaN. Output (0, 1) (centre
    # x = 2) puts only 1/2 of 2.25 on them -> (1*3 + .25*5 + .5*6) / 1.75 = 29/7; (1, 1) gives
    # them weight 0.
    x[0, 0, 0, 1] = NAN
    out = impl(x, 2, 2)[0, 0]
    assert torch.isnan(out[0, 0])
    assert out[0, 1].item() == pytest.approx(29 / 7, abs=1e-12)
    assert out[1, 1].item() == pytest.approx(23 / 3, abs=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("impl", [downsample, downsample_reference])
def test_nan_more_than_half_rule_1d(impl, dtype):
    # 1 x 5 -> 1 x 3: s = 2, centres 0, 2, 4. Output 1 reads x1, x2, x3 with weights 1/2, 1, 1/2.
    def out(values):
        return impl(torch.tensor(values, dtype=dtype).reshape(1, 1, 1, 5), 1, 3)[0, 0, 0]

    torch.testing.assert_close(out([1, 2, 3, 4, 5]), torch.tensor([4 / 3, 3, 14 / 3], dtype=dtype))
    # NaN at x2: weight 1 of 2, exactly half -> stays valid: (.5*2 + .5*4) / 1 = 3.
    assert out([1, 2, NAN, 4, 5])[1].item() == pytest.approx(3.0)
    # NaN at x1 and x3: again exactly half -> valid, only x2 remains: 3.
    assert out([1, NAN, 3, NAN, 5])[1].item() == pytest.approx(3.0)
    # NaN at x1 and x2: 1.5 of 2 on output 1 -> NaN. Output 0 (weights 1, 1/2 on x0, x1) has
    # 1/2 of 1.5 on NaN -> valid, x0 alone: 1. Output 2 (x3, x4; x2 has weight 0): 14/3.
    result = out([1, NAN, NAN, 4, 5])
    assert torch.isnan(result[1])
    assert result[0].item() == pytest.approx(1.0)
    assert result[2].item() == pytest.approx((0.5 * 4 + 5) / 1.5)
    # NaN at x0 alone: 1 of 1.5 on output 0 -> NaN; output 1 does not see x0.
    result = out([NAN, 2, 3, 4, 5])
    assert torch.isnan(result[0]) and result[1].item() == pytest.approx(3.0)
    # Everything NaN -> NaN everywhere.
    assert torch.isnan(out([NAN] * 5)).all()


# Exact ties in real numbers (NaN weight exactly half of the window's, checked with fractions
# below) with non-dyadic tent weights: summed in different orders, float32 and float64 land
# on either side of 1/2 (these three flipped between the two implementations without the tie
# tolerance). (H_in, W_in, H_out, W_out), output pixel (dy, dx), NaN input pixels (y, x).
EXACT_TIES = [
    ((16, 19, 5, 7), (3, 4), [(10, 12), (11, 13), (8, 12), (13, 10), (11, 14), (14, 13), (8, 11), (10, 11),
                              (13, 12), (11, 10), (9, 13), (9, 12), (12, 11), (13, 14), (8, 14), (9, 11),
                              (13, 11), (14, 10)]),
    ((11, 16, 4, 5), (0, 1), [(0, 2), (0, 6), (0, 5), (1, 4), (0, 7), (3, 3), (3, 5), (0, 4), (1, 3), (3, 1),
                              (2, 7)]),
    ((11, 13, 4, 5), (3, 1), [(8, 2), (9, 1), (10, 3), (7, 1), (7, 3), (9, 2), (8, 5), (7, 2), (10, 4),
                              (10, 5)]),
]


def _exact_tent(n_in, n_out, d):
    scale = Fraction(n_in - 1, n_out - 1)
    return [max(Fraction(0), 1 - abs(i - d * scale) / scale) for i in range(n_in)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("impl", [downsample, downsample_reference])
@pytest.mark.parametrize("sizes, pixel, nan_pixels", EXACT_TIES)
def test_exact_half_stays_valid_whatever_the_rounding(sizes, pixel, nan_pixels, impl, dtype):
    h_in, w_in, h_out, w_out = sizes
    tent_y, tent_x = _exact_tent(h_in, h_out, pixel[0]), _exact_tent(w_in, w_out, pixel[1])
    total = sum(tent_y) * sum(tent_x)
    assert sum(tent_y[y] * tent_x[x] for y, x in nan_pixels) == total / 2  # a real tie
    x = torch.arange(h_in * w_in, dtype=dtype).reshape(1, 1, h_in, w_in)
    for y, xx in nan_pixels:
        x[0, 0, y, xx] = NAN
    value = impl(x, h_out, w_out)[0, 0, pixel[0], pixel[1]]
    expected = sum(tent_y[y] * tent_x[xx] * (y * w_in + xx) for y in range(h_in) for xx in range(w_in)
                   if (y, xx) not in nan_pixels) / (total / 2)
    assert value.item() == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("impl", [downsample, downsample_reference])
def test_hand_computed_single_output_pixel(impl):
    # W_out = 1: centre c = (3 - 1) / 2 = 1, scale s = (3 + 1) / 2 = 2, weights 1/2, 1, 1/2:
    #   out = (.5*1 + 1*2 + .5*6) / 2 = 2.75.   H: 1 -> 1, c = 0, s = 1, weight 1.
    x = torch.tensor([1.0, 2.0, 6.0], dtype=torch.float64).reshape(1, 1, 1, 3)
    assert impl(x, 1, 1).item() == pytest.approx(2.75, abs=1e-12)
    # 2 x 1 -> 1 x 1: c = 1/2, s = 3/2, weights 2/3 each; one NaN is exactly half -> the other.
    x = torch.tensor([[4.0], [NAN]], dtype=torch.float64).reshape(1, 1, 2, 1)
    assert impl(x, 1, 1).item() == pytest.approx(4.0, abs=1e-12)


def test_values_are_not_rescaled_across_the_six_loss_scales():
    # A constant disparity of 37 full-resolution pixels stays 37 at 1/2 ... 1/64, as the
    # multi-scale loss compares it with predictions in full-resolution pixels.
    x = torch.full((1, 1, 128, 128), 37.0)
    for factor in (2, 4, 8, 16, 32, 64):
        out = downsample(x, 128 // factor, 128 // factor)
        assert out.shape == (1, 1, 128 // factor, 128 // factor)
        torch.testing.assert_close(out, torch.full_like(out, 37.0))


def test_linear_ramp_is_sampled_at_the_align_corners_centres():
    # Tent weights are symmetric around c, so away from the border a ramp v = 3x is read at c.
    x = (3.0 * torch.arange(25, dtype=torch.float64)).reshape(1, 1, 1, 25).expand(1, 1, 3, 25)
    out = downsample(x, 3, 5)[0, 0, 1]  # s = 6: centres 0, 6, 12, 18, 24
    torch.testing.assert_close(out[1:4], torch.tensor([18.0, 36.0, 54.0], dtype=torch.float64))


def test_errors_name_the_problem():
    x = torch.zeros(1, 1, 8, 8)
    with pytest.raises(ValueError, match="upsampling"):
        downsample(x, 16, 8)
    with pytest.raises(ValueError, match="B x C x H x W"):
        downsample(torch.zeros(8, 8), 4, 4)
    with pytest.raises(ValueError, match="floating point"):
        downsample(torch.zeros(1, 1, 8, 8, dtype=torch.int64), 4, 4)
    with pytest.raises(ValueError, match="positive"):
        downsample(x, 0, 4)


def test_module_sizes_and_forward_only():
    x = _ground_truth((2, 1, 20, 24), torch.float32, seed=3).requires_grad_(False)
    expected = downsample(x, 5, 6)
    torch.testing.assert_close(Downsample(5, 6)(x), expected, equal_nan=True)
    torch.testing.assert_close(Downsample()(x, size=(5, 6)), expected, equal_nan=True)
    torch.testing.assert_close(Downsample(9, 9)(x, like=torch.zeros(2, 1, 5, 6)), expected, equal_nan=True)
    assert "top_height=5" in repr(Downsample(5, 6))
    with pytest.raises(ValueError, match="output size"):
        Downsample()(x)
    with pytest.raises(ValueError, match="not both"):
        Downsample()(x, size=(5, 6), like=expected)
    with pytest.raises(ValueError, match="both top_height and top_width"):
        Downsample(top_height=5)
    # Forward only: even a prediction-like input that requires grad gives a plain tensor.
    y = torch.rand(1, 1, 9, 9, requires_grad=True)
    out = Downsample(3, 3)(y)
    assert not out.requires_grad and out.grad_fn is None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    x = _ground_truth((2, 1, 33, 47), dtype, seed=11)
    gpu = downsample(x.cuda(), 9, 5)
    assert gpu.device.type == "cuda"
    _assert_same(gpu.cpu(), downsample_reference(x, 9, 5), dtype)
