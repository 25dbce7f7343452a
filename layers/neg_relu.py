"""NegReLU: Caffe's negative rectifier of the DispNetC train net (Mayer et al., CVPR 2016).

DispNetC predicts NEGATIVE disparity; the train net puts a NegReLU between every
``predict_flowN`` and its loss, so a prediction of the wrong sign costs as much as a
prediction of zero. Elementwise, any shape::

    bottom[0] x    any shape
    top[0]    out  same shape

    out = x   where x < 0
          0   elsewhere (x >= 0, and NaN)

    d out / d x = 1 where x < 0, 0 elsewhere;   grad_x = g * [x < 0]

with ``g`` the incoming gradient (top[0]'s diff). The kink at 0 takes gradient 0 (the
comparison is strict, as in the forward).

Three faces: ``neg_relu`` (functional), ``NegReLUFunction`` (hand-written backward) and the
module ``NegReLU`` (no parameters). The forward is a clamp, so there is no separate slow
reference: the tests state the formula elementwise.
"""
import torch
from torch import nn

__all__ = ["NegReLU", "neg_relu", "NegReLUFunction"]


def _negative_part(x: torch.Tensor) -> torch.Tensor:
    if not torch.is_floating_point(x):
        raise ValueError(f"NegReLU expects a floating point blob, got {x.dtype} of shape {tuple(x.shape)}")
    # min(x, 0), then NaN -> 0 (NaN < 0 is false); -inf stays. Arithmetic rather than
    # torch.where on the mask x < 0, which is several times slower on CPU.
    return torch.nan_to_num(x.clamp(max=0), nan=0.0, neginf=float("-inf"))


def neg_relu(x: torch.Tensor) -> torch.Tensor:
    """Functional NegReLU (plain tensor ops, used for export and inference)."""
    return _negative_part(x)


class NegReLUFunction(torch.autograd.Function):
    """NegReLU with the backward written out: the gradient passes where x < 0."""

    @staticmethod
    def forward(ctx, x):
        out = _negative_part(x)
        ctx.save_for_backward(x < 0)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (passes,) = ctx.saved_tensors
        # The mask multiply is torch.where(passes, grad_out, 0) for finite gradients, and faster.
        return grad_out * passes


class NegReLU(nn.Module):
    """Caffe ``NegReLU`` layer (no parameters); see the module docstring."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export() or not torch.is_grad_enabled() or not x.requires_grad:
            return neg_relu(x)
        return NegReLUFunction.apply(x)
