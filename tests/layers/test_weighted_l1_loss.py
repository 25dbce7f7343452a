"""WeightedL1Loss: forward against the boolean-indexing reference, hand-written backward by
gradcheck and by hand, weights, NaN targets, input checks."""
import pytest
import torch

from layers import WeightedL1Loss, weighted_l1_loss, weighted_l1_loss_reference
from layers.weighted_l1_loss import WeightedL1LossFunction

NAN = float("nan")
SHAPES = [(2, 1, 5, 7), (3, 2, 4, 3), (1, 1, 9, 6)]
WEIGHT_KINDS = ["none", "per_sample", "per_pixel", "full"]


def _pair(shape, dtype, nan_fraction=0.3, seed=0):
    """pred and target with |pred - target| >= 0.05 (away from the kink), some targets NaN."""
    generator = torch.Generator().manual_seed(seed)
    pred = -40.0 * torch.rand(shape, generator=generator, dtype=torch.float64)
    gap = 0.05 + 3.0 * torch.rand(shape, generator=generator, dtype=torch.float64)
    sign = torch.where(torch.rand(shape, generator=generator) < 0.5, -1.0, 1.0).double()
    target = pred + sign * gap
    target[torch.rand(shape, generator=generator) < nan_fraction] = NAN
    return pred.to(dtype), target.to(dtype)


def _weight(kind, shape, dtype, seed=1):
    generator = torch.Generator().manual_seed(seed)
    if kind == "none":
        return None
    if kind == "per_sample":  # Zoom and Learn: 1.2 for synthetic pairs, 1.0 for target-domain pairs
        return torch.tensor([1.2 if b % 2 == 0 else 1.0 for b in range(shape[0])], dtype=dtype)
    if kind == "per_pixel":
        return (0.5 + torch.rand((shape[0], 1) + tuple(shape[2:]), generator=generator, dtype=torch.float64)).to(dtype)
    return (0.5 + torch.rand(shape, generator=generator, dtype=torch.float64)).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kind", WEIGHT_KINDS)
@pytest.mark.parametrize("shape", SHAPES)
def test_forward_matches_reference(shape, kind, dtype):
    pred, target = _pair(shape, dtype, seed=sum(shape))
    weight = _weight(kind, shape, dtype)
    value = weighted_l1_loss(pred, target, weight)
    expected = weighted_l1_loss_reference(pred, target, weight)
    assert value.dim() == 0 and value.dtype == dtype
    assert expected.item() > 0.05, "trivial loss"
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(value.double(), expected, rtol=tol, atol=tol)
    torch.testing.assert_close(WeightedL1LossFunction.apply(pred, target, weight), value, rtol=tol, atol=tol)


@pytest.mark.parametrize("kind", WEIGHT_KINDS)
def test_non_contiguous_inputs(kind):
    base_pred, base_target = _pair((2, 1, 7, 5), torch.float32, seed=5)
    pred, target = base_pred.transpose(2, 3), base_target.transpose(2, 3)  # 2 x 1 x 5 x 7 views
    assert not pred.is_contiguous()
    weight = _weight(kind, pred.shape, torch.float32)
    if weight is not None and weight.dim() == 4:
        weight = weight.transpose(2, 3).contiguous().transpose(2, 3)  # non-contiguous too
    torch.testing.assert_close(weighted_l1_loss(pred, target, weight).double(),
                               weighted_l1_loss_reference(pred, target, weight), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", WEIGHT_KINDS)
@pytest.mark.parametrize("shape", SHAPES[:2])
def test_gradcheck_pred(shape, kind):
    # Only pred has a gradient (target and weight get None); float64, away from |diff| = 0.
    pred, target = _pair(shape, torch.float64, seed=11)
    weight = _weight(kind, shape, torch.float64)
    pred.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: WeightedL1LossFunction.apply(p, target, weight), (pred,),
                                    eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("kind", WEIGHT_KINDS)
def test_backward_matches_autograd_of_reference(kind):
    shape = (3, 1, 6, 5)
    pred, target = _pair(shape, torch.float64, seed=13)
    weight = _weight(kind, shape, torch.float64)
    p1, p2 = pred.clone().requires_grad_(True), pred.clone().requires_grad_(True)
    WeightedL1LossFunction.apply(p1, target, weight).backward()
    weighted_l1_loss_reference(p2, target, weight).backward()
    assert p1.grad.abs().max() > 0
    torch.testing.assert_close(p1.grad, p2.grad, rtol=1e-12, atol=1e-15)


def test_loss_weight_scales_the_gradient_exactly():
    pred, target = _pair((2, 1, 6, 6), torch.float64, seed=17)
    weight = _weight("per_sample", pred.shape, torch.float64)
    p1, p2 = pred.clone().requires_grad_(True), pred.clone().requires_grad_(True)
    WeightedL1Loss()(p1, target, weight).backward()
    (3.7 * WeightedL1Loss()(p2, target, weight)).backward()
    assert p1.grad.abs().max() > 0
    torch.testing.assert_close(p2.grad, 3.7 * p1.grad, rtol=1e-15, atol=0)


def test_hand_computed_weights_and_nan_targets():
    # B = 2, one row of 3 per sample. Sample 0 (synthetic, weight 1.2): diffs -2, +1, NaN target.
    # Sample 1 (target domain, weight 1.0): diffs +4, NaN, NaN. N = 3 valid entries (not the
    # weight sum 1.2 + 1.2 + 1.0 = 3.4):
    #   loss = (1.2*2 + 1.2*1 + 1.0*4) / 3 = 7.6 / 3
    #   grad = weight * sign(diff) / 3: [-1.2, 1.2, 0] / 3 and [1, 0, 0] / 3
    pred = torch.tensor([[[[-3.0, -5.0, -1.0]]], [[[-2.0, -7.0, -4.0]]]], dtype=torch.float64,
                        requires_grad=True)
    target = torch.tensor([[[[-1.0, -6.0, NAN]]], [[[-6.0, NAN, NAN]]]], dtype=torch.float64)
    weight = torch.tensor([1.2, 1.0], dtype=torch.float64)
    loss = WeightedL1Loss()(pred, target, weight)
    assert loss.item() == pytest.approx(7.6 / 3, abs=1e-14)
    loss.backward()
    expected = torch.tensor([[[[-1.2, 1.2, 0.0]]], [[[1.0, 0.0, 0.0]]]], dtype=torch.float64) / 3
    torch.testing.assert_close(pred.grad, expected, rtol=0, atol=1e-15)
    # A uniform weight is a real emphasis: 1.2 everywhere gives 1.2 x the unweighted loss.
    uniform = weighted_l1_loss(pred, target, torch.full((2,), 1.2, dtype=torch.float64))
    assert uniform.item() == pytest.approx(1.2 * weighted_l1_loss(pred, target).item(), rel=1e-14)


def test_per_pixel_weight_map_broadcasts():
    pred, target = _pair((2, 3, 4, 5), torch.float64, seed=19)
    weight_map = _weight("per_pixel", pred.shape, torch.float64)  # 2 x 1 x 4 x 5
    p1 = pred.clone().requires_grad_(True)
    WeightedL1Loss()(p1, target, weight_map).backward()
    valid = ~torch.isnan(target)
    expected = weight_map.expand_as(pred) * torch.sign(pred - target.nan_to_num()) * valid / valid.sum()
    torch.testing.assert_close(p1.grad, expected, rtol=1e-14, atol=0)


def test_sign_of_zero_difference_is_zero():
    pred = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[1.0, 0.0, 5.0]], dtype=torch.float64)
    WeightedL1Loss()(pred, target).backward()
    torch.testing.assert_close(pred.grad, torch.tensor([[0.0, 1.0, -1.0]], dtype=torch.float64) / 3)


@pytest.mark.parametrize("kind", ["none", "per_sample", "per_pixel"])
def test_all_nan_target_gives_zero_and_zero_gradient(kind):
    pred = torch.randn(2, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    target = torch.full((2, 1, 4, 4), NAN, dtype=torch.float64)
    weight = _weight(kind, pred.shape, torch.float64)
    loss = WeightedL1Loss()(pred, target, weight)
    assert loss.item() == 0.0
    (3.7 * loss).backward()
    assert not torch.isnan(pred.grad).any() and torch.equal(pred.grad, torch.zeros_like(pred))
    assert weighted_l1_loss(pred.detach(), target, weight).item() == 0.0
    assert weighted_l1_loss_reference(pred.detach(), target, weight).item() == 0.0


def test_no_gradient_to_target_or_weight():
    pred, target = _pair((2, 1, 3, 3), torch.float64, seed=23)
    pred.requires_grad_(True)
    target.requires_grad_(True)
    weight = torch.tensor([1.2, 1.0], dtype=torch.float64, requires_grad=True)
    loss = WeightedL1Loss()(pred, target, weight)
    assert "WeightedL1LossFunction" in type(loss.grad_fn).__name__
    loss.backward()
    assert pred.grad is not None and target.grad is None and weight.grad is None
    # The functional form detaches them too.
    weighted_l1_loss(pred, target, weight).backward()
    assert target.grad is None and weight.grad is None


def test_module_without_grad_uses_the_functional_form():
    pred, target = _pair((2, 1, 3, 3), torch.float32, seed=29)
    with torch.no_grad():
        loss = WeightedL1Loss()(pred, target)
    assert loss.grad_fn is None
    assert loss.item() == pytest.approx(weighted_l1_loss_reference(pred, target).item(), rel=1e-6)


def test_errors_name_the_input():
    pred, target = _pair((2, 1, 3, 3), torch.float32, seed=31)
    with pytest.raises(ValueError, match=r"same shape.*\(2, 1, 3, 3\).*\(2, 1, 3, 4\)"):
        weighted_l1_loss(pred, torch.zeros(2, 1, 3, 4))
    with pytest.raises(ValueError, match="length B = 2"):
        weighted_l1_loss(pred, target, torch.ones(3))
    with pytest.raises(ValueError, match="broadcastable"):
        weighted_l1_loss(pred, target, torch.ones(2, 1, 3, 2))
    with pytest.raises(ValueError, match="broadcastable"):
        weighted_l1_loss(pred, target, torch.ones(3, 3))
    bad_pred = pred.clone()
    bad_pred[0, 0, 1, 1] = NAN
    with pytest.raises(ValueError, match="pred .* contains NaN"):
        weighted_l1_loss(bad_pred, target)
    bad_pred[0, 0, 1, 1] = float("inf")
    with pytest.raises(ValueError, match="pred .* inf"):
        WeightedL1Loss()(bad_pred.requires_grad_(True), target)
    with pytest.raises(ValueError, match="weight .* contains NaN"):
        weighted_l1_loss(pred, target, torch.tensor([1.0, NAN]))
    with pytest.raises(ValueError, match="dtype"):
        weighted_l1_loss(pred, target.double())
