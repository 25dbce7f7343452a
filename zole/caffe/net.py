"""The in-memory form of a Caffe checkpoint, shared by the binary and HDF5 readers and writers.

Only what a checkpoint carries for loading weights is kept: the net name and, per layer, its
name, type string, bottoms, tops and blobs. Layer parameters (kernel sizes...) are the
prototxt's business and are not read.
"""
from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np


@dataclass
class CaffeBlob:
    """One ``BlobProto``: ``data`` has the blob's shape (float32 or float64 as stored).

    ``legacy_shape`` is True when the shape came from the 4-D ``num/channels/height/width``
    fields of pre-2015 Caffe; Caffe then pads the target shape with leading 1s before comparing
    (a bias of N values is stored as 1x1x1xN), and so does ``zole.caffe.mapping``.
    """

    data: np.ndarray
    legacy_shape: bool = False

    @property
    def shape(self) -> Tuple[int, ...]:
        return tuple(self.data.shape)


@dataclass
class CaffeLayer:
    """One ``LayerParameter`` (or upgraded ``V1LayerParameter``); ``type`` is the Caffe type
    string (``"Convolution"``, ``"Deconvolution"``...; an unknown V1 enum ``n`` is ``"V1_<n>"``)."""

    name: str
    type: str
    blobs: List[CaffeBlob] = field(default_factory=list)
    bottom: List[str] = field(default_factory=list)
    top: List[str] = field(default_factory=list)


@dataclass
class CaffeNet:
    """A ``NetParameter``: ``layers`` in file order; ``v1`` tells which field held them
    (legacy ``layers`` = 2, or current ``layer`` = 100)."""

    name: str = ""
    layers: List[CaffeLayer] = field(default_factory=list)
    v1: bool = False

    def layer(self, name: str) -> CaffeLayer:
        for layer in self.layers:
            if layer.name == name:
                return layer
        raise KeyError(f"no layer named {name!r} in Caffe net {self.name!r}")
