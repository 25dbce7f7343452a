"""NegReLU: forward elementwise against the formula, hand-written backward by gradcheck."""
import pytest
import torch

from layers import NegReLU, neg_relu
from layers.neg_relu import NegReLUFunction


def _away_from_kink(shape, dtype, seed=0):
    """Values in [-3, 3] with |x| >= 1e-2, about half of them negative."""
    generator = torch.Generator().manual_seed(seed)
    magnitude = 1e-2 + 3.0 * torch.rand(shape, generator=generator, dtype=torch.float64)
    sign = torch.where(torch.rand(shape, generator=generator) < 0.5, -1.0, 1.0).double()
    return (sign * magnitude).to(dtype)


def _formula(x):
    """top = x where x < 0 else 0, element by element in Python."""
    flat = [v if v < 0 else 0.0 for v in x.double().flatten().tolist()]
    return torch.tensor(flat, dtype=torch.float64).reshape(x.shape).to(x.dtype)


@pytest.mark.parametrize("contiguous", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(2, 1, 5, 7), (1, 3, 4, 9), (11,)])
def test_forward_matches_formula(shape, dtype, contiguous):
    x = _away_from_kink(shape, dtype, seed=len(shape))
    if not contiguous:
        x = x.transpose(0, -1)
        assert not x.is_contiguous() or x.dim() == 1
    expected = _formula(x)
    assert (expected < 0).any() and (expected == 0).any()
    for out in (neg_relu(x), NegReLUFunction.apply(x), NegReLU()(x)):
        assert out.shape == x.shape and out.dtype == dtype
        assert torch.equal(out, expected)


def test_zero_and_nan_map_to_zero():
    x = torch.tensor([-2.0, 0.0, -0.0, 3.0, float("nan"), float("-inf")])
    assert torch.equal(neg_relu(x), torch.tensor([-2.0, 0.0, 0.0, 0.0, 0.0, float("-inf")]))


@pytest.mark.parametrize("shape", [(2, 1, 4, 5), (3, 7)])
def test_gradcheck(shape):
    x = _away_from_kink(shape, torch.float64, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(NegReLUFunction.apply, (x,), eps=1e-6, atol=1e-10)


def test_gradient_passes_where_negative_and_scales_with_loss_weight():
    x = torch.tensor([-1.5, 0.0, 2.0, -1e-3, 1e-3], dtype=torch.float64, requires_grad=True)
    out = NegReLU()(x)
    assert "NegReLUFunction" in type(out.grad_fn).__name__
    upstream = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64)
    (3.7 * (out * upstream).sum()).backward()
    torch.testing.assert_close(x.grad, 3.7 * torch.tensor([1.0, 0.0, 0.0, 4.0, 0.0], dtype=torch.float64),
                               rtol=1e-15, atol=0)


def test_module_without_grad_and_bad_dtype():
    x = _away_from_kink((2, 3), torch.float32)
    with torch.no_grad():
        assert NegReLU()(x.requires_grad_(True)).grad_fn is None
    with pytest.raises(ValueError, match="floating point"):
        neg_relu(torch.tensor([1, -1]))
