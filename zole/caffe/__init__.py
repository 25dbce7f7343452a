"""Caffe checkpoints without Caffe: binary ``.caffemodel`` (protobuf wire format) and
``.caffemodel.h5``, and their mapping to our state_dict by Caffe layer name."""
from .caffemodel import decode_caffemodel, encode_caffemodel, read_caffemodel
from .errors import BlobMismatchError, CaffeFormatError
from .hdf5 import read_caffe_hdf5, write_caffe_hdf5
from .mapping import caffe_net_from_state_dict, infer_config, state_dict_from_caffe
from .net import CaffeBlob, CaffeLayer, CaffeNet

__all__ = [
    "BlobMismatchError",
    "CaffeBlob",
    "CaffeFormatError",
    "CaffeLayer",
    "CaffeNet",
    "caffe_net_from_state_dict",
    "decode_caffemodel",
    "encode_caffemodel",
    "infer_config",
    "read_caffe_hdf5",
    "read_caffemodel",
    "state_dict_from_caffe",
    "write_caffe_hdf5",
]
