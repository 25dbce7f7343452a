"""Caffe HDF5 checkpoints (``*.caffemodel.h5``), read and written with h5py.

Layout (Caffe's ``Net::ToHDF5`` / ``CopyTrainedLayersFromHDF5``)::

    /data/<layer name>/0   float32 dataset with blob 0's shape (weight)
    /data/<layer name>/1   blob 1 (bias), ...

HDF5 keeps no layer types, so layers read back with ``type == ""``; the order of layers is
HDF5's name order (Caffe matches layers by name, so order carries no meaning).
"""
from pathlib import Path

import h5py
import numpy as np

from .errors import CaffeFormatError
from .net import CaffeBlob, CaffeLayer, CaffeNet

DATA_GROUP = "data"
# What h5py raised on 400 truncated or bit-flipped Caffe HDF5 files (bad B-tree nodes,
# truncated datasets, corrupt type descriptions).
_DAMAGED_FILE_ERRORS = (OSError, KeyError, RuntimeError, ValueError)


def read_caffe_hdf5(path) -> CaffeNet:
    """Read every layer group under ``/data``; errors name the file and the layer."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such Caffe HDF5 file")
    try:
        h5file = h5py.File(path, "r")
    except OSError as error:
        raise CaffeFormatError(f"{path}: not a readable HDF5 file ({error})") from None
    try:
        with h5file:
            return CaffeNet(name=path.name, layers=_read_layers(h5file, path))
    except CaffeFormatError:
        raise
    except _DAMAGED_FILE_ERRORS as error:
        raise CaffeFormatError(f"{path}: damaged HDF5 file ({type(error).__name__}: "
                               f"{error})") from None


def _read_layers(h5file: h5py.File, path: Path):
    data = h5file.get(DATA_GROUP)
    if not isinstance(data, h5py.Group):
        raise CaffeFormatError(f"{path}: no '{DATA_GROUP}' group, not a Caffe HDF5 model "
                               f"(top-level keys: {sorted(h5file.keys())})")
    layers = []
    for name, group in data.items():
        if not isinstance(group, h5py.Group):
            raise CaffeFormatError(f"{path}: /{DATA_GROUP}/{name} is not a layer group")
        names = sorted(group.keys(), key=lambda key: (len(key), key))
        if names != [str(index) for index in range(len(names))]:
            raise CaffeFormatError(f"{path}: layer {name!r} has blobs {names}; Caffe names them "
                                   "'0', '1', ... without gaps")
        layers.append(CaffeLayer(name=name, type="",
                                 blobs=[_read_blob(group[key], path) for key in names]))
    if not layers:
        raise CaffeFormatError(f"{path}: the '{DATA_GROUP}' group has no layers")
    return layers


def _read_blob(dataset, path: Path) -> CaffeBlob:
    if not isinstance(dataset, h5py.Dataset) or dataset.dtype.kind != "f":
        kind = dataset.dtype if isinstance(dataset, h5py.Dataset) else "a group"
        raise CaffeFormatError(f"{path}: {dataset.name} is {kind}, Caffe blobs are float "
                               "datasets")
    return CaffeBlob(np.asarray(dataset[()]))


def write_caffe_hdf5(path, net: CaffeNet):
    """Write ``net``'s blobs as float32 datasets, one group per layer, in place at ``path``
    (``zole.checkpoint.save_any`` wraps this in an atomic write)."""
    with h5py.File(path, "w") as h5file:
        data = h5file.create_group(DATA_GROUP)
        for layer in net.layers:
            if not layer.name or "/" in layer.name or layer.name in (".", ".."):
                raise ValueError(f"layer name {layer.name!r} cannot name an HDF5 group")
            group = data.create_group(layer.name)
            for index, blob in enumerate(layer.blobs):
                group.create_dataset(str(index), data=np.asarray(blob.data, dtype=np.float32))
