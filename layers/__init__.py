"""Caffe-style custom layers of DispNetC and Zoom and Learn.

Each layer lives in its own file with three faces: a functional form, a
``torch.autograd.Function`` with a hand-written backward, and an ``nn.Module`` holding
the Caffe parameters under their Caffe names.
"""
from .correlation1d import Correlation1D, correlation1d, correlation1d_reference
from .downsample import Downsample, downsample, downsample_reference
from .graph_laplacian import GraphLaplacianLayer, graph_laplacian_loss, graph_laplacian_reference
from .neg_relu import NegReLU, neg_relu
from .weighted_l1_loss import WeightedL1Loss, weighted_l1_loss, weighted_l1_loss_reference

__all__ = [
    "Correlation1D",
    "correlation1d",
    "correlation1d_reference",
    "WeightedL1Loss",
    "weighted_l1_loss",
    "weighted_l1_loss_reference",
    "Downsample",
    "downsample",
    "downsample_reference",
    "NegReLU",
    "neg_relu",
    "GraphLaplacianLayer",
    "graph_laplacian_loss",
    "graph_laplacian_reference",
]
