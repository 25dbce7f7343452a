"""Binary .caffemodel decoding and encoding.

Independent oracles: literal bytes assembled by hand from the protobuf encoding rules, and the
``google.protobuf`` runtime (installed with onnx) driven by a caffe.proto subset built here
from the field numbers of the Caffe release's ``src/caffe/proto/caffe.proto`` (Mayer et al.,
CVPR 2016) - our code needs neither.
"""
import json

import numpy as np
import pytest

from zole.caffe.caffemodel import (MAX_BLOB_AXES, decode_caffemodel, encode_caffemodel,
                                   read_caffemodel, v1_type_enum, v1_type_name)
from zole.caffe.errors import CaffeFormatError
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet
from zole.caffe.protobuf_wire import MessageWriter

RNG = np.random.default_rng(7)


def _tiny_net(v1=False) -> CaffeNet:
    return CaffeNet(name="tiny", v1=v1, layers=[
        CaffeLayer("conv1", "Convolution", [
            CaffeBlob(RNG.standard_normal((4, 3, 3, 3)).astype(np.float32)),
            CaffeBlob(RNG.standard_normal(4).astype(np.float32))], ["img0"], ["conv1a"]),
        CaffeLayer("ReLU1", "ReLU", [], ["conv1a"], ["conv1a"]),
        CaffeLayer("deconv1", "Deconvolution", [
            CaffeBlob(RNG.standard_normal((4, 2, 4, 4)).astype(np.float32)),
            CaffeBlob(np.zeros(2, dtype=np.float32))], ["conv1a"], ["deconv1"]),
    ])


def _assert_same_net(decoded: CaffeNet, original: CaffeNet, legacy=False):
    assert decoded.name == original.name
    assert [(layer.name, layer.type, layer.bottom, layer.top) for layer in decoded.layers] == \
        [(layer.name, layer.type, layer.bottom, layer.top) for layer in original.layers]
    for got_layer, want_layer in zip(decoded.layers, original.layers):
        assert len(got_layer.blobs) == len(want_layer.blobs)
        for got, want in zip(got_layer.blobs, want_layer.blobs):
            want_shape = (1,) * (4 - want.data.ndim) + want.shape if legacy else want.shape
            assert got.shape == want_shape and got.legacy_shape == legacy
            assert np.array_equal(got.data.reshape(-1), want.data.reshape(-1))


# -- hand-assembled bytes ----------------------------------------------------------------------
def test_decodes_hand_assembled_bytes():
    blob = (b"\x2a\x08" + np.array([1.5, -2.0], "<f4").tobytes()  # data=5, packed, 8 bytes
            + b"\x3a\x03\x0a\x01\x02")                            # shape=7 { dim=1 packed [2] }
    layer = (b"\x0a\x05conv1" b"\x12\x0bConvolution"             # name=1, type=2
             b"\x1a\x04img0" b"\x22\x05conv1"                     # bottom=3, top=4
             + b"\x3a" + bytes([len(blob)]) + blob)               # blobs=7
    data = b"\x0a\x03net" + b"\xa2\x06" + bytes([len(layer)]) + layer  # name=1, layer=100
    net = decode_caffemodel(data)
    assert net.name == "net" and not net.v1
    (conv1,) = net.layers
    assert (conv1.name, conv1.type, conv1.bottom, conv1.top) == \
        ("conv1", "Convolution", ["img0"], ["conv1"])
    assert conv1.blobs[0].shape == (2,) and conv1.blobs[0].data.tolist() == [1.5, -2.0]
    # Our writer produces the same bytes for the same net (fields in number order).
    assert encode_caffemodel(net) == data


def test_decodes_hand_assembled_v1_layer_with_legacy_shape_and_unpacked_double():
    blob = (b"\x08\x01\x10\x01\x18\x01\x20\x02"                   # num/channels/height/width
            + b"\x41" + np.float64(0.25).tobytes()                # double_data=8, unpacked
            + b"\x41" + np.float64(-4.0).tobytes())
    layer = (b"\x12\x04data" b"\x1a\x05conv1" b"\x22\x05conv1"   # bottom=2, top=3, name=4
             b"\x28\x04"                                          # type=5: CONVOLUTION
             + b"\x32" + bytes([len(blob)]) + blob)               # blobs=6
    net = decode_caffemodel(b"\x12" + bytes([len(layer)]) + layer)  # layers=2
    assert net.v1
    (conv1,) = net.layers
    assert (conv1.name, conv1.type, conv1.bottom, conv1.top) == \
        ("conv1", "Convolution", ["data"], ["conv1"])
    assert conv1.blobs[0].shape == (1, 1, 1, 2) and conv1.blobs[0].legacy_shape
    assert conv1.blobs[0].data.dtype == np.float64
    assert conv1.blobs[0].data.reshape(-1).tolist() == [0.25, -4.0]


@pytest.mark.parametrize("enum_value, type_name", [
    (4, "Convolution"), (39, "Deconvolution"), (18, "ReLU"), (3, "Concat"), (1000, "V1_1000")])
def test_v1_layer_types(enum_value, type_name):
    assert v1_type_name(enum_value) == type_name
    assert v1_type_enum(type_name) == enum_value


def test_v1_writer_refuses_a_type_without_enum():
    net = CaffeNet(layers=[CaffeLayer("img0s_aug", "DataAugmentation")])
    with pytest.raises(ValueError, match="DataAugmentation.*no V1 enum"):
        encode_caffemodel(net, v1=True)


# -- round trips through our writer --------------------------------------------------------------
@pytest.mark.parametrize("options", [
    {}, {"v1": True}, {"double": True}, {"packed": False}, {"legacy_shape": True},
    {"v1": True, "double": True, "packed": False, "legacy_shape": True},
], ids=str)
def test_round_trip(options):
    net = _tiny_net()
    decoded = decode_caffemodel(encode_caffemodel(net, **options))
    assert decoded.v1 == options.get("v1", False)
    _assert_same_net(decoded, net, legacy=options.get("legacy_shape", False))
    expected_dtype = np.float64 if options.get("double") else np.float32
    assert decoded.layers[0].blobs[0].data.dtype == expected_dtype


def test_data_split_over_several_fields_is_concatenated():
    blob = MessageWriter()
    blob.packed_fixed(5, np.array([1, 2], np.float32), "<f4")
    blob.unpacked_fixed(5, np.array([3], np.float32), "<f4")
    blob.varint(99, 0)  # an unknown field between the chunks
    blob.packed_fixed(5, np.array([4, 5, 6], np.float32), "<f4")
    shape = MessageWriter()
    shape.unpacked_varints(1, [2, 3])
    blob.message(7, shape)
    layer = MessageWriter()
    layer.string(1, "x")
    layer.message(7, blob)
    net = MessageWriter()
    net.message(100, layer)
    (decoded,) = decode_caffemodel(net.to_bytes()).layers[0].blobs
    assert decoded.data.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_unknown_fields_of_every_wire_type_are_skipped():
    unknown = (b"\xc8\x3e\x05"                      # field 1001 varint
               b"\xd1\x3e" + b"\x00" * 8 +          # fixed64
               b"\xda\x3e\x02ab"                    # length-delimited
               b"\xe3\x3e\x08\x01\xe4\x3e"          # group { field 1 varint } end
               b"\xed\x3e" + b"\x00" * 4)           # fixed32
    blob = MessageWriter()
    blob.raw(unknown)
    blob.packed_fixed(5, np.array([7.0], np.float32), "<f4")
    blob.packed_fixed(6, np.array([9.0], np.float32), "<f4")  # diff: skipped
    layer = MessageWriter()
    layer.raw(unknown)
    layer.string(1, "conv1")
    layer.message(7, blob)
    net = MessageWriter()
    net.raw(unknown)
    net.message(100, layer)
    net.raw(unknown)
    decoded = decode_caffemodel(net.to_bytes())
    assert decoded.layers[0].name == "conv1"
    # No shape and no legacy dims: a 0-D blob of one value, as in Caffe.
    (blob,) = decoded.layers[0].blobs
    assert blob.shape == () and blob.data.tolist() == 7.0


# -- google.protobuf as an oracle ----------------------------------------------------------------
def _oracle(packed: bool):
    """NetParameter, LayerParameter, V1LayerParameter, BlobProto, BlobShape classes."""
    pytest.importorskip("google.protobuf")
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    package = f"oracle_{'packed' if packed else 'unpacked'}"
    file_proto = descriptor_pb2.FileDescriptorProto(name=f"{package}.proto", package=package,
                                                    syntax="proto2")
    schema = {
        "BlobShape": [("dim", 1, F.TYPE_INT64, True)],
        "BlobProto": [("num", 1, F.TYPE_INT32, False), ("channels", 2, F.TYPE_INT32, False),
                      ("height", 3, F.TYPE_INT32, False), ("width", 4, F.TYPE_INT32, False),
                      ("data", 5, F.TYPE_FLOAT, True), ("diff", 6, F.TYPE_FLOAT, True),
                      ("shape", 7, "BlobShape", False), ("double_data", 8, F.TYPE_DOUBLE, True),
                      ("double_diff", 9, F.TYPE_DOUBLE, True)],
        "LayerParameter": [("name", 1, F.TYPE_STRING, False), ("type", 2, F.TYPE_STRING, False),
                           ("bottom", 3, F.TYPE_STRING, True), ("top", 4, F.TYPE_STRING, True),
                           ("loss_weight", 5, F.TYPE_FLOAT, True),
                           ("blobs", 7, "BlobProto", True), ("phase", 10, F.TYPE_INT32, False)],
        # type is an enum in caffe.proto; int32 has the same varint encoding and keeps
        # unknown values.
        "V1LayerParameter": [("bottom", 2, F.TYPE_STRING, True), ("top", 3, F.TYPE_STRING, True),
                             ("name", 4, F.TYPE_STRING, False), ("type", 5, F.TYPE_INT32, False),
                             ("blobs", 6, "BlobProto", True),
                             ("blobs_lr", 7, F.TYPE_FLOAT, True)],
        "NetParameter": [("name", 1, F.TYPE_STRING, False),
                         ("layers", 2, "V1LayerParameter", True),
                         ("input", 3, F.TYPE_STRING, True),
                         ("layer", 100, "LayerParameter", True)],
    }
    for message_name, fields in schema.items():
        message = file_proto.message_type.add(name=message_name)
        for name, number, field_type, repeated in fields:
            field = message.field.add(name=name, number=number,
                                      label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
            if isinstance(field_type, str):
                field.type, field.type_name = F.TYPE_MESSAGE, f".{package}.{field_type}"
            else:
                field.type = field_type
                if repeated and field_type not in (F.TYPE_STRING,):
                    field.options.packed = packed
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_proto)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{name}"))
            for name in schema}


def _fill_oracle_blob(message, blob: CaffeBlob, *, double: bool, legacy: bool):
    if legacy:
        message.num, message.channels, message.height, message.width = \
            (1,) * (4 - blob.data.ndim) + blob.shape
    else:
        message.shape.dim.extend(blob.shape)
    values = blob.data.reshape(-1).tolist()
    (message.double_data if double else message.data).extend(values)
    message.diff.extend([0.5] * min(3, len(values)))  # must be skipped


@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("v1, double, legacy", [(False, False, False), (True, False, True),
                                                (False, True, False), (True, True, False)])
def test_decodes_what_google_protobuf_writes(packed, v1, double, legacy):
    classes = _oracle(packed)
    net = _tiny_net(v1=v1)
    message = classes["NetParameter"](name=net.name)
    message.input.append("img0")
    for layer in net.layers:
        if v1:
            layer_message = message.layers.add(name=layer.name, type=v1_type_enum(layer.type))
            layer_message.blobs_lr.extend([1.0, 0.0])
        else:
            layer_message = message.layer.add(name=layer.name, type=layer.type, phase=1)
            layer_message.loss_weight.append(0.2)
        layer_message.bottom.extend(layer.bottom)
        layer_message.top.extend(layer.top)
        for blob in layer.blobs:
            _fill_oracle_blob(layer_message.blobs.add(), blob, double=double, legacy=legacy)
    decoded = decode_caffemodel(message.SerializeToString())
    assert decoded.v1 == v1
    _assert_same_net(decoded, net, legacy=legacy)


@pytest.mark.parametrize("options", [{}, {"v1": True, "packed": False, "legacy_shape": True},
                                     {"double": True}], ids=str)
def test_google_protobuf_reads_what_we_write(options):
    classes = _oracle(packed=options.get("packed", True))
    net = _tiny_net()
    message = classes["NetParameter"].FromString(encode_caffemodel(net, **options))
    layers = message.layers if options.get("v1") else message.layer
    assert message.name == net.name and len(layers) == len(net.layers)
    for layer_message, layer in zip(layers, net.layers):
        assert layer_message.name == layer.name and list(layer_message.top) == layer.top
        if options.get("v1"):
            assert layer_message.type == v1_type_enum(layer.type)
        else:
            assert layer_message.type == layer.type
        for blob_message, blob in zip(layer_message.blobs, layer.blobs):
            if options.get("legacy_shape"):
                shape = (blob_message.num, blob_message.channels, blob_message.height,
                         blob_message.width)
                assert shape == (1,) * (4 - blob.data.ndim) + blob.shape
            else:
                assert tuple(blob_message.shape.dim) == blob.shape
            values = blob_message.double_data if options.get("double") else blob_message.data
            assert np.array_equal(np.array(values, np.float32), blob.data.reshape(-1))


# -- malformed nets ------------------------------------------------------------------------------
def _layer_with_blob(blob: MessageWriter, v1=False) -> bytes:
    layer = MessageWriter()
    layer.string(4 if v1 else 1, "conv1")
    layer.message(6 if v1 else 7, blob)
    net = MessageWriter()
    net.message(2 if v1 else 100, layer)
    return net.to_bytes()


def _blob(shape, values, field=5) -> MessageWriter:
    blob = MessageWriter()
    shape_message = MessageWriter()
    shape_message.packed_varints(1, shape)
    blob.message(7, shape_message)
    if values is not None:
        blob.packed_fixed(field, np.asarray(values), "<f8" if field == 8 else "<f4")
    return blob


@pytest.mark.parametrize("data, message", [
    (b"", "no layers"),
    (_layer_with_blob(_blob([2, 3], [1.0] * 5)), "shape 2x3 needs 6 values, the file has 5"),
    (_layer_with_blob(_blob([2, -3], [])), "negative dimension"),
    (_layer_with_blob(_blob([2 ** 40, 2 ** 40], [1.0])), "needs 1208925819614629174706176"),
    (_layer_with_blob(_blob([1] * (MAX_BLOB_AXES + 1), [1.0])), "more than 32"),
], ids=["empty", "count", "negative", "huge", "axes"])
def test_malformed_blobs_fail_with_a_clear_message(data, message):
    with pytest.raises(CaffeFormatError, match=message):
        decode_caffemodel(data)


def test_blob_error_names_the_layer_and_blob():
    with pytest.raises(CaffeFormatError, match=r"layer\[0\] 'conv1'\.blobs\[0\]"):
        decode_caffemodel(_layer_with_blob(_blob([2], [1.0])))


def test_both_data_and_double_data_fail():
    blob = _blob([1], [1.0])
    blob.packed_fixed(8, np.array([1.0]), "<f8")
    with pytest.raises(CaffeFormatError, match="both data"):
        decode_caffemodel(_layer_with_blob(blob))


def test_both_layer_and_layers_fail():
    net = MessageWriter()
    for field, name_field in ((2, 4), (100, 1)):
        layer = MessageWriter()
        layer.string(name_field, "x")
        net.message(field, layer)
    with pytest.raises(CaffeFormatError, match="both legacy 'layers'"):
        decode_caffemodel(net.to_bytes())


def test_v0_layer_fails():
    layer = MessageWriter()
    layer.message(1, MessageWriter())
    net = MessageWriter()
    net.message(2, layer)
    with pytest.raises(CaffeFormatError, match="V0 layer format"):
        decode_caffemodel(net.to_bytes())


def test_known_field_with_a_wrong_wire_type_fails():
    layer = MessageWriter()
    layer.varint(1, 5)  # name must be a string
    net = MessageWriter()
    net.message(100, layer)
    with pytest.raises(CaffeFormatError, match=r"field 1 \(name\) has wire type varint"):
        decode_caffemodel(net.to_bytes())


def _foreign_files(tmp_path):
    png = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)) * 4
    files = {
        "empty.caffemodel": b"",
        "image.caffemodel": png,
        "config.caffemodel": json.dumps({"layers": [{"name": "conv1"}]}).encode(),
        "random.caffemodel": np.random.default_rng(3).bytes(4096),
        "text.caffemodel": b"name: \"DispNetC\"\nlayer { name: \"conv1\" }\n",
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    return [tmp_path / name for name in files]


def test_foreign_files_fail_naming_the_file(tmp_path):
    for path in _foreign_files(tmp_path):
        with pytest.raises(CaffeFormatError, match="not a valid binary Caffe model") as info:
            read_caffemodel(path)
        assert str(path) in str(info.value)


def test_truncated_file_fails(tmp_path):
    data = encode_caffemodel(_tiny_net())
    for cut in (len(data) - 1, len(data) // 2, 3):
        path = tmp_path / f"cut{cut}.caffemodel"
        path.write_bytes(data[:cut])
        with pytest.raises(CaffeFormatError, match="truncated"):
            read_caffemodel(path)


def test_missing_file_is_a_file_not_found_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such Caffe model file"):
        read_caffemodel(tmp_path / "absent.caffemodel")
