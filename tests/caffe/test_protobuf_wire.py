"""The protobuf wire reader/writer against hand-assembled bytes and hostile inputs."""
import tracemalloc

import numpy as np
import pytest

from zole.caffe.errors import CaffeFormatError
from zole.caffe.protobuf_wire import (MAX_DEPTH, MAX_GROUP_DEPTH, WIRE_END_GROUP, WIRE_FIXED32,
                                      WIRE_FIXED64, WIRE_LENGTH_DELIMITED, WIRE_START_GROUP,
                                      WIRE_VARINT, MessageWriter, WireReader, encode_tag,
                                      encode_varint)


@pytest.mark.parametrize("value, encoded", [
    (0, b"\x00"), (1, b"\x01"), (127, b"\x7f"), (128, b"\x80\x01"), (300, b"\xac\x02"),
    (2 ** 64 - 1, b"\xff" * 9 + b"\x01"),
    (-1, b"\xff" * 9 + b"\x01"),  # int64 -1 is 2**64 - 1 in two's complement
])
def test_varint_bytes_match_the_protobuf_encoding(value, encoded):
    assert encode_varint(value) == encoded
    reader = WireReader(encoded)
    decoded = reader.read_int64() if value < 0 else reader.read_varint()
    assert decoded == value and reader.at_end()


def test_int32_keeps_the_low_32_bits_of_a_negative_varint():
    assert WireReader(encode_varint(-5)).read_int32() == -5


def test_varint_longer_than_10_bytes_fails():
    with pytest.raises(CaffeFormatError, match="longer than 10 bytes"):
        WireReader(b"\x80" * 10 + b"\x01").read_varint()


def test_varint_above_64_bits_fails():
    with pytest.raises(CaffeFormatError, match="64 bits"):
        WireReader(b"\xff" * 9 + b"\x02").read_varint()


def test_truncated_varint_fails():
    with pytest.raises(CaffeFormatError, match="truncated"):
        WireReader(b"\x80\x80").read_varint()


def test_claimed_huge_length_fails_without_allocating():
    data = encode_tag(1, WIRE_LENGTH_DELIMITED) + encode_varint(2 ** 60) + b"abc"
    reader = WireReader(data)
    reader.read_tag()
    tracemalloc.start()
    try:
        with pytest.raises(CaffeFormatError, match=f"needs {2 ** 60} bytes, 3 remain"):
            reader.read_bytes("payload")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20


@pytest.mark.parametrize("tag, message", [(b"\x00", "invalid field number 0"),
                                          (b"\x0e", "invalid wire type 6"),
                                          (b"\x0f", "invalid wire type 7")])
def test_invalid_tags_fail(tag, message):
    with pytest.raises(CaffeFormatError, match=message):
        WireReader(tag).read_tag()


def _skip_all(data: bytes):
    reader = WireReader(data)
    fields = []
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        if field == 99:
            fields.append(reader.read_varint())
        else:
            reader.skip(field, wire_type)
    return fields


def test_every_wire_type_is_skipped_and_the_next_field_is_read():
    data = (encode_tag(1, WIRE_VARINT) + encode_varint(2 ** 63)
            + encode_tag(2, WIRE_FIXED64) + b"\x01" * 8
            + encode_tag(3, WIRE_LENGTH_DELIMITED) + b"\x03xyz"
            + encode_tag(4, WIRE_START_GROUP)
            + encode_tag(5, WIRE_VARINT) + b"\x07"
            + encode_tag(6, WIRE_START_GROUP) + encode_tag(6, WIRE_END_GROUP)
            + encode_tag(4, WIRE_END_GROUP)
            + encode_tag(7, WIRE_FIXED32) + b"\x02" * 4
            + encode_tag(99, WIRE_VARINT) + b"\x2a")
    assert _skip_all(data) == [42]


@pytest.mark.parametrize("data, message", [
    (encode_tag(4, WIRE_START_GROUP) + encode_tag(5, WIRE_END_GROUP), "closes the group"),
    (encode_tag(4, WIRE_START_GROUP) + encode_tag(5, WIRE_VARINT) + b"\x01", "not closed"),
    (encode_tag(4, WIRE_END_GROUP), "without a matching start-group"),
    (encode_tag(4, WIRE_START_GROUP) * (MAX_GROUP_DEPTH + 1), "nested deeper"),
    (encode_tag(2, WIRE_FIXED64) + b"\x01" * 7, "truncated"),
    (encode_tag(2, WIRE_FIXED32) + b"\x01" * 3, "truncated"),
])
def test_malformed_unknown_fields_fail(data, message):
    with pytest.raises(CaffeFormatError, match=message):
        _skip_all(data)


def test_message_depth_is_bounded():
    with pytest.raises(CaffeFormatError, match=f"deeper than {MAX_DEPTH}"):
        WireReader(b"", depth=MAX_DEPTH + 1)


@pytest.mark.parametrize("dtype", ["<f4", "<f8"])
def test_packed_and_unpacked_floats_decode_alike(dtype):
    values = np.random.default_rng(0).standard_normal(1000).astype(dtype)
    for packed in (True, False):
        writer = MessageWriter()
        (writer.packed_fixed if packed else writer.unpacked_fixed)(5, values, dtype)
        writer.varint(6, 1)
        reader = WireReader(writer.to_bytes())
        field, wire_type = reader.read_tag()
        decoded = reader.read_repeated_fixed(field, wire_type, dtype, "data")
        assert np.array_equal(decoded, values)
        # The unpacked run stops at the next field, which is still readable.
        assert reader.read_tag() == (6, WIRE_VARINT) and reader.read_varint() == 1


def test_unpacked_floats_are_one_tag_per_value():
    writer = MessageWriter()
    writer.unpacked_fixed(5, np.array([1.0, -2.0], dtype="<f4"), "<f4")
    assert writer.to_bytes() == (b"\x2d" + np.float32(1.0).tobytes()
                                 + b"\x2d" + np.float32(-2.0).tobytes())


def test_unpacked_run_with_a_cut_last_value_fails():
    data = (b"\x2d" + b"\x00" * 4) * 3 + b"\x2d\x00\x00"
    reader = WireReader(data)
    reader.read_tag()
    values = reader.read_repeated_fixed(5, WIRE_FIXED32, "<f4", "data")
    assert values.size == 3
    with pytest.raises(CaffeFormatError, match="truncated"):
        reader.read_tag()
        reader.read_repeated_fixed(5, WIRE_FIXED32, "<f4", "data")


def test_packed_floats_with_a_partial_value_fail():
    reader = WireReader(encode_tag(5, WIRE_LENGTH_DELIMITED) + b"\x06" + b"\x00" * 6)
    reader.read_tag()
    with pytest.raises(CaffeFormatError, match="not a multiple of 4"):
        reader.read_repeated_fixed(5, WIRE_LENGTH_DELIMITED, "<f4", "data")


def test_float_field_with_a_varint_wire_type_fails():
    reader = WireReader(encode_tag(5, WIRE_VARINT) + b"\x01")
    reader.read_tag()
    with pytest.raises(CaffeFormatError, match="expected fixed32 or packed"):
        reader.read_repeated_fixed(5, WIRE_VARINT, "<f4", "data")


@pytest.mark.parametrize("packed", [True, False])
def test_repeated_int64_packed_or_not(packed):
    writer = MessageWriter()
    (writer.packed_varints if packed else writer.unpacked_varints)(1, [3, 2 ** 40, -7])
    reader = WireReader(writer.to_bytes())
    values = []
    while not reader.at_end():
        field, wire_type = reader.read_tag()
        values += reader.read_repeated_varint(field, wire_type, 32, "dim")
    assert values == [3, 2 ** 40, -7]


def test_packed_int64_over_the_count_limit_fails():
    writer = MessageWriter()
    writer.packed_varints(1, [1] * 5)
    reader = WireReader(writer.to_bytes())
    field, wire_type = reader.read_tag()
    with pytest.raises(CaffeFormatError, match="more than 4 values"):
        reader.read_repeated_varint(field, wire_type, 4, "dim")


def test_nested_message_reader_stays_inside_its_bytes():
    inner = MessageWriter()
    inner.varint(1, 5)
    outer = MessageWriter()
    outer.message(2, inner)
    outer.varint(3, 9)
    reader = WireReader(outer.to_bytes())
    assert reader.read_tag() == (2, WIRE_LENGTH_DELIMITED)
    sub = reader.read_message("inner")
    assert sub.read_tag() == (1, WIRE_VARINT) and sub.read_varint() == 5 and sub.at_end()
    assert reader.read_tag() == (3, WIRE_VARINT) and reader.read_varint() == 9
