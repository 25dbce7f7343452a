"""Binary ``.caffemodel`` files: a serialised ``NetParameter``, read and written without Caffe.

Field numbers (``src/caffe/proto/caffe.proto`` of the DispNet/FlowNet Caffe release, Mayer et al.,
CVPR 2016)::

    NetParameter      name = 1, layers = 2 (legacy V1LayerParameter), layer = 100 (LayerParameter)
    LayerParameter    name = 1, type = 2 (string), bottom = 3, top = 4, blobs = 7
    V1LayerParameter  layer = 1 (V0, not supported), bottom = 2, top = 3, name = 4,
                      type = 5 (enum, ``V1_LAYER_TYPES``), blobs = 6
    BlobProto         num = 1, channels = 2, height = 3, width = 4 (legacy 4-D shape, int32),
                      data = 5 (float), diff = 6, shape = 7 (BlobShape), double_data = 8,
                      double_diff = 9
    BlobShape         dim = 1 (int64)

A blob's shape is ``(num, channels, height, width)`` when any legacy field is present (absent
ones are 0, as in Caffe), else ``shape.dim``, else ``()`` (one value). Its values are
``double_data`` when that is non-empty, else ``data``; either may be packed or not. Every
other field (layer parameters, ``diff``...) is skipped by its wire type.
"""
import math
from pathlib import Path
from typing import List

import numpy as np

from .errors import CaffeFormatError
from .net import CaffeBlob, CaffeLayer, CaffeNet
from .protobuf_wire import (WIRE_LENGTH_DELIMITED, WIRE_VARINT, MessageWriter, WireReader,
                            wire_type_name)

NET_NAME = 1
NET_LAYERS_V1 = 2
NET_LAYER = 100

LAYER_NAME = 1
LAYER_TYPE = 2
LAYER_BOTTOM = 3
LAYER_TOP = 4
LAYER_BLOBS = 7

V1_LAYER_V0 = 1
V1_BOTTOM = 2
V1_TOP = 3
V1_NAME = 4
V1_TYPE = 5
V1_BLOBS = 6

BLOB_NUM = 1
BLOB_CHANNELS = 2
BLOB_HEIGHT = 3
BLOB_WIDTH = 4
BLOB_DATA = 5
BLOB_SHAPE = 7
BLOB_DOUBLE_DATA = 8
BLOB_LEGACY_FIELDS = (BLOB_NUM, BLOB_CHANNELS, BLOB_HEIGHT, BLOB_WIDTH)
_LEGACY_NAMES = {BLOB_NUM: "num", BLOB_CHANNELS: "channels", BLOB_HEIGHT: "height",
                 BLOB_WIDTH: "width"}

BLOBSHAPE_DIM = 1
# Caffe's kMaxBlobAxes.
MAX_BLOB_AXES = 32

# V1LayerParameter.LayerType -> the type string Caffe's UpgradeV1LayerType gives it.
V1_LAYER_TYPES = {
    0: "", 1: "Accuracy", 2: "BNLL", 3: "Concat", 4: "Convolution", 5: "Data", 6: "Dropout",
    7: "EuclideanLoss", 8: "Flatten", 9: "HDF5Data", 10: "HDF5Output", 11: "Im2col",
    12: "ImageData", 13: "InfogainLoss", 14: "InnerProduct", 15: "LRN",
    16: "MultinomialLogisticLoss", 17: "Pooling", 18: "ReLU", 19: "Sigmoid", 20: "Softmax",
    21: "SoftmaxWithLoss", 22: "Split", 23: "TanH", 24: "WindowData", 25: "Eltwise",
    26: "Power", 27: "SigmoidCrossEntropyLoss", 28: "HingeLoss", 29: "MemoryData",
    30: "ArgMax", 31: "Threshold", 32: "DummyData", 33: "Slice", 34: "MVN", 35: "AbsVal",
    36: "Silence", 37: "ContrastiveLoss", 38: "Exp", 39: "Deconvolution",
}
_V1_ENUM_OF_TYPE = {name: number for number, name in V1_LAYER_TYPES.items()}
_UNKNOWN_V1_PREFIX = "V1_"


def v1_type_name(enum_value: int) -> str:
    """Type string of a V1 enum value; values this table does not know stay ``"V1_<n>"``."""
    return V1_LAYER_TYPES.get(enum_value, f"{_UNKNOWN_V1_PREFIX}{enum_value}")


def v1_type_enum(type_name: str) -> int:
    """Inverse of ``v1_type_name``; a type without a V1 enum value raises ValueError."""
    if type_name in _V1_ENUM_OF_TYPE:
        return _V1_ENUM_OF_TYPE[type_name]
    suffix = type_name[len(_UNKNOWN_V1_PREFIX):]
    if type_name.startswith(_UNKNOWN_V1_PREFIX) and suffix.isdigit():
        return int(suffix)
    raise ValueError(f"layer type {type_name!r} has no V1 enum value; write it in the current "
                     "'layer' format or name it 'V1_<n>'")


# -- reading ---------------------------------------------------------------------------------
def read_caffemodel(path) -> CaffeNet:
    """Decode the ``.caffemodel`` at ``path``; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such Caffe model file")
    try:
        return decode_caffemodel(path.read_bytes())
    except CaffeFormatError as error:
        raise CaffeFormatError(f"{path}: not a valid binary Caffe model: {error}") from None


def decode_caffemodel(data) -> CaffeNet:
    """Decode serialised ``NetParameter`` bytes. A net with no layers is refused (an empty file,
    or a foreign one whose bytes happen to parse as unknown fields)."""
    reader = WireReader(data, path="NetParameter")
    net = CaffeNet()
    v1_layers, layers = [], []
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field == NET_NAME:
            net.name = _read_string(reader, field, wire_type, "name")
        elif field == NET_LAYERS_V1:
            _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, "layers")
            v1_layers.append(_decode_v1_layer(
                reader.read_message(f"NetParameter.layers[{len(v1_layers)}]")))
        elif field == NET_LAYER:
            _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, "layer")
            layers.append(_decode_layer(reader.read_message(f"NetParameter.layer[{len(layers)}]")))
        else:
            reader.skip(field, wire_type)
    if v1_layers and layers:
        raise CaffeFormatError(f"the net has both legacy 'layers' ({len(v1_layers)}) and "
                               f"current 'layer' ({len(layers)}) fields; Caffe refuses that too")
    if not v1_layers and not layers:
        raise CaffeFormatError(f"no layers in {len(data)} bytes: not a Caffe model")
    net.layers = v1_layers or layers
    net.v1 = bool(v1_layers)
    return net


def _expect_wire_type(reader: WireReader, field: int, wire_type: int, expected: int, what: str):
    if wire_type != expected:
        reader.error(f"field {field} ({what}) has wire type {wire_type_name(wire_type)}, "
                     f"expected {wire_type_name(expected)}")


def _read_string(reader: WireReader, field: int, wire_type: int, what: str) -> str:
    _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, what)
    return reader.read_string(what)


def _decode_layer(reader: WireReader) -> CaffeLayer:
    layer = CaffeLayer(name="", type="")
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field == LAYER_NAME:
            layer.name = _read_string(reader, field, wire_type, "name")
            reader.path = f"{reader.path} '{layer.name}'"
        elif field == LAYER_TYPE:
            layer.type = _read_string(reader, field, wire_type, "type")
        elif field == LAYER_BOTTOM:
            layer.bottom.append(_read_string(reader, field, wire_type, "bottom"))
        elif field == LAYER_TOP:
            layer.top.append(_read_string(reader, field, wire_type, "top"))
        elif field == LAYER_BLOBS:
            _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, "blobs")
            layer.blobs.append(_decode_blob(
                reader.read_message(f"{reader.path}.blobs[{len(layer.blobs)}]")))
        else:
            reader.skip(field, wire_type)
    return layer


def _decode_v1_layer(reader: WireReader) -> CaffeLayer:
    layer = CaffeLayer(name="", type=v1_type_name(0))
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field == V1_NAME:
            layer.name = _read_string(reader, field, wire_type, "name")
            reader.path = f"{reader.path} '{layer.name}'"
        elif field == V1_TYPE:
            _expect_wire_type(reader, field, wire_type, WIRE_VARINT, "type")
            layer.type = v1_type_name(reader.read_int32("type"))
        elif field == V1_BOTTOM:
            layer.bottom.append(_read_string(reader, field, wire_type, "bottom"))
        elif field == V1_TOP:
            layer.top.append(_read_string(reader, field, wire_type, "top"))
        elif field == V1_BLOBS:
            _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, "blobs")
            layer.blobs.append(_decode_blob(
                reader.read_message(f"{reader.path}.blobs[{len(layer.blobs)}]")))
        elif field == V1_LAYER_V0:
            reader.error("V0 layer format (Caffe before 2014) is not supported; upgrade the "
                         "model with Caffe's upgrade_net_proto_binary")
        else:
            reader.skip(field, wire_type)
    return layer


def _decode_shape(reader: WireReader) -> List[int]:
    dims = []
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field == BLOBSHAPE_DIM:
            dims.extend(reader.read_repeated_varint(field, wire_type,
                                                    MAX_BLOB_AXES - len(dims), "dim"))
            if len(dims) > MAX_BLOB_AXES:
                reader.error(f"blob shape has more than {MAX_BLOB_AXES} axes")
        else:
            reader.skip(field, wire_type)
    return dims


def _decode_blob(reader: WireReader) -> CaffeBlob:
    legacy = {}
    dims = None
    float_chunks, double_chunks = [], []
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field in BLOB_LEGACY_FIELDS:
            _expect_wire_type(reader, field, wire_type, WIRE_VARINT, _LEGACY_NAMES[field])
            legacy[field] = reader.read_int32(_LEGACY_NAMES[field])
        elif field == BLOB_DATA:
            float_chunks.append(reader.read_repeated_fixed(field, wire_type, "<f4", "data"))
        elif field == BLOB_DOUBLE_DATA:
            double_chunks.append(reader.read_repeated_fixed(field, wire_type, "<f8",
                                                            "double_data"))
        elif field == BLOB_SHAPE:
            _expect_wire_type(reader, field, wire_type, WIRE_LENGTH_DELIMITED, "shape")
            if dims is not None:
                reader.error("blob has two 'shape' fields")
            dims = _decode_shape(reader.read_message(f"{reader.path}.shape"))
        else:
            reader.skip(field, wire_type)

    if legacy:
        shape = tuple(legacy.get(field, 0) for field in BLOB_LEGACY_FIELDS)
    else:
        shape = tuple(dims or ())
    if any(dim < 0 for dim in shape):
        reader.error(f"blob shape {shape} has a negative dimension")
    count = math.prod(shape)
    float_count = sum(chunk.size for chunk in float_chunks)
    double_count = sum(chunk.size for chunk in double_chunks)
    if float_count and double_count:
        reader.error(f"blob has both data ({float_count} values) and double_data "
                     f"({double_count} values)")
    chunks = double_chunks if double_count else float_chunks
    values_count = double_count or float_count
    if values_count != count:
        reader.error(f"blob of shape {'x'.join(map(str, shape)) or '()'} needs {count} values, "
                     f"the file has {values_count}")
    if len(chunks) == 1:
        values = chunks[0]
    elif chunks:
        values = np.concatenate(chunks)
    else:
        values = np.zeros(0, dtype="<f8" if double_count else "<f4")
    return CaffeBlob(values.reshape(shape), legacy_shape=bool(legacy))


# -- writing ---------------------------------------------------------------------------------
def encode_caffemodel(net: CaffeNet, *, v1: bool = None, double: bool = False,
                      packed: bool = True, legacy_shape: bool = False) -> bytes:
    """Serialise ``net`` as ``NetParameter`` bytes, fields in number order as Caffe writes them.

    ``v1``: legacy ``layers`` (V1 enum types) instead of ``layer`` (default: ``net.v1``).
    ``double``: values in ``double_data`` instead of ``data`` (float32 values stay exact).
    ``packed``: repeated values (and ``shape.dim``) packed, or one field per value.
    ``legacy_shape``: ``num/channels/height/width`` (padded with leading 1s, at most 4-D)
    instead of ``shape``.
    """
    v1 = net.v1 if v1 is None else v1
    writer = MessageWriter()
    if net.name:
        writer.string(NET_NAME, net.name)
    for layer in net.layers:
        message = _encode_layer(layer, v1=v1, double=double, packed=packed,
                                legacy_shape=legacy_shape)
        writer.message(NET_LAYERS_V1 if v1 else NET_LAYER, message)
    return writer.to_bytes()


def _encode_layer(layer: CaffeLayer, *, v1: bool, **blob_options) -> MessageWriter:
    writer = MessageWriter()
    blobs = [_encode_blob(blob.data, layer.name, **blob_options) for blob in layer.blobs]
    if v1:
        for bottom in layer.bottom:
            writer.string(V1_BOTTOM, bottom)
        for top in layer.top:
            writer.string(V1_TOP, top)
        writer.string(V1_NAME, layer.name)
        writer.varint(V1_TYPE, v1_type_enum(layer.type))
        for blob in blobs:
            writer.message(V1_BLOBS, blob)
    else:
        writer.string(LAYER_NAME, layer.name)
        writer.string(LAYER_TYPE, layer.type)
        for bottom in layer.bottom:
            writer.string(LAYER_BOTTOM, bottom)
        for top in layer.top:
            writer.string(LAYER_TOP, top)
        for blob in blobs:
            writer.message(LAYER_BLOBS, blob)
    return writer


def _encode_blob(data: np.ndarray, layer_name: str, *, double: bool, packed: bool,
                 legacy_shape: bool) -> MessageWriter:
    data = np.asarray(data)
    writer = MessageWriter()
    if legacy_shape:
        if data.ndim > 4:
            raise ValueError(f"layer {layer_name!r}: a {data.ndim}-D blob {data.shape} has no "
                             "legacy 4-D shape")
        for field, dim in zip(BLOB_LEGACY_FIELDS, (1,) * (4 - data.ndim) + data.shape):
            writer.varint(field, dim)
    dtype = "<f8" if double else "<f4"
    value_field = BLOB_DOUBLE_DATA if double else BLOB_DATA
    if not double:
        _encode_values(writer, value_field, data, dtype, packed)
    if not legacy_shape:
        shape = MessageWriter()
        if packed:
            shape.packed_varints(BLOBSHAPE_DIM, data.shape)
        else:
            shape.unpacked_varints(BLOBSHAPE_DIM, data.shape)
        writer.message(BLOB_SHAPE, shape)
    if double:
        _encode_values(writer, value_field, data, dtype, packed)
    return writer


def _encode_values(writer: MessageWriter, field: int, data: np.ndarray, dtype: str,
                   packed: bool):
    if data.size == 0:
        return
    if packed:
        writer.packed_fixed(field, data, dtype)
    else:
        writer.unpacked_fixed(field, data, dtype)
