"""DispNetC / DispNetS of the Caffe release, named layer by layer as its prototxt."""
from .dispnet import (INPUT_MULTIPLE, PREDICTIONS, VIEWS, CorrelationSpec, DispNetC, DispNetS,
                      LayerSpec, build_model, compute_channel_mean, preprocess)
from .param_groups import param_groups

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
    "param_groups",
    "preprocess",
]
