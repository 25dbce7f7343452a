"""DispNetC / DispNetS of the Caffe release, named layer by layer as its prototxt."""
from .dispnet import (INPUT_MULTIPLE, PREDICTIONS, VIEWS, CorrelationSpec, DispNetC, DispNetS,
                      LayerSpec, build_model, compute_channel_mean, preprocess)
from .param_groups import make_trainable, param_groups

__all__ = [
    "INPUT_MULTIPLE",
    "PREDICTIONS",
    "VIEWS",
    "CorrelationSpec",
    "DispNetC",
    "DispNetS",
    "LayerSpec",
    "build_model",
    "compute_channel_mean",
    "make_trainable",
    "param_groups",
    "preprocess",
]
