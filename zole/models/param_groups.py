"""Optimiser parameter groups that mirror the prototxt's ``param { lr_mult decay_mult }`` blocks.

Caffe scales each blob's learning rate by ``lr_mult`` and its L2 weight decay by
``decay_mult``. The release (``ROLE_PARAMS`` of ``zole.models.dispnet``) uses three kinds::

    encoder convolutions   weight lr 1 decay 1,  bias lr 1 decay 0
    decoder convolutions   weight lr 1 decay 0,  bias lr 1 decay 0   (Convolution1 .. 11)
    deconvolutions         weight lr 1 decay 0,  bias lr 0 decay 0   (deconvN, upsample_flow*)

Blobs with lr_mult 0 (the deconvolution biases) are left out of every group: they are frozen
(requires_grad False) at their constant filler value 0. Caffe's Adam adds
``weight_decay * decay_mult * w`` to the gradient, which is what ``torch.optim.Adam``'s
``weight_decay`` does (L2, not AdamW's decoupled decay).
"""
from __future__ import annotations

from typing import Dict, List

from torch import nn

from .dispnet import LayerSpec

__all__ = ["param_groups", "make_trainable"]


def make_trainable(model: nn.Module) -> nn.Module:
    """``model`` with every blob learning except those of lr_mult 0 (frozen, as a fresh
    ``build_model`` has them): for a loaded model, which ``load_checkpoint`` gives with no
    gradients."""
    for name, _, module in model.caffe_layers():
        spec: LayerSpec = model.layer_spec(name)
        for param_name, (lr_mult, _) in (("weight", spec.weight_mult), ("bias", spec.bias_mult)):
            getattr(module, param_name).requires_grad_(lr_mult != 0)
    return model


def param_groups(model: nn.Module, weight_decay: float) -> List[Dict[str, object]]:
    """Groups for ``torch.optim``: one per (lr_mult, decay_mult) pair in first-seen prototxt
    order, each ``{"params", "weight_decay": weight_decay * decay_mult, "lr_mult", "decay_mult",
    "names"}``. ``lr_mult`` is kept for a scheduler (every learning blob of DispNet has 1)."""
    if not weight_decay >= 0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay!r}")
    groups: Dict[tuple, Dict[str, object]] = {}
    covered = set()
    for name, _, module in model.caffe_layers():
        spec: LayerSpec = model.layer_spec(name)
        for param_name, (lr_mult, decay_mult) in (("weight", spec.weight_mult),
                                                  ("bias", spec.bias_mult)):
            parameter = getattr(module, param_name)
            covered.add(id(parameter))
            if lr_mult == 0:
                if parameter.requires_grad:
                    raise ValueError(f"{name}.{param_name} has lr_mult 0 in the prototxt but "
                                     "requires_grad is True; it must stay frozen")
                continue
            group = groups.setdefault((lr_mult, decay_mult), {
                "params": [], "weight_decay": weight_decay * decay_mult,
                "lr_mult": lr_mult, "decay_mult": decay_mult, "names": []})
            group["params"].append(parameter)
            group["names"].append(f"{name}.{param_name}")
    stray = [name for name, parameter in model.named_parameters()
             if parameter.requires_grad and id(parameter) not in covered]
    if stray:
        raise ValueError(f"parameters outside the Caffe layer table: {stray}")
    return list(groups.values())
