"""The protobuf wire format, read and written without a compiled ``.proto``.

A protobuf message is a sequence of fields. Each field is a varint tag
``field_number << 3 | wire_type`` followed by a payload whose extent the wire type gives:

=========  ================  ==============================================================
wire type  name              payload
=========  ================  ==============================================================
0          varint            1..10 bytes, 7 bits each, least significant group first
1          fixed64           8 bytes little-endian (``double``)
2          length-delimited  a varint length, then that many bytes (string, sub-message,
                             packed repeated scalars)
3, 4       start/end group   proto1 groups: fields up to the matching end-group tag
5          fixed32           4 bytes little-endian (``float``)
=========  ================  ==============================================================

A repeated scalar may be *packed* (one length-delimited field holding all values back to back)
or *unpacked* (one field per value); a reader must accept both
(https://protobuf.dev/programming-guides/encoding/).

A model file is untrusted input, so ``WireReader``:

- checks every length the file claims against the bytes actually present before it slices or
  allocates anything (a claimed 2**60-byte field fails at once, it is never allocated),
- rejects varints longer than ``MAX_VARINT_BYTES``,
- bounds sub-message nesting by ``MAX_DEPTH`` and group nesting by ``MAX_GROUP_DEPTH``,
- never loops without consuming bytes, so every input ends in bounded time.

Every problem raises ``CaffeFormatError`` naming the byte offset and the field path.
Long unpacked runs of floats (38 M of them in DispNetC) are decoded with numpy, not per value.
"""
from typing import List, Sequence, Tuple

import numpy as np

from .errors import CaffeFormatError

WIRE_VARINT = 0
WIRE_FIXED64 = 1
WIRE_LENGTH_DELIMITED = 2
WIRE_START_GROUP = 3
WIRE_END_GROUP = 4
WIRE_FIXED32 = 5
_WIRE_NAMES = {
    WIRE_VARINT: "varint",
    WIRE_FIXED64: "fixed64",
    WIRE_LENGTH_DELIMITED: "length-delimited",
    WIRE_START_GROUP: "start-group",
    WIRE_END_GROUP: "end-group",
    WIRE_FIXED32: "fixed32",
}

# 64 bits at 7 bits per byte: the longest valid varint has 10 bytes.
MAX_VARINT_BYTES = 10
# Caffe nests NetParameter > LayerParameter > BlobProto > BlobShape (4 levels); 32 leaves room
# for any schema while keeping a hostile file from building deep recursion.
MAX_DEPTH = 32
MAX_GROUP_DEPTH = 32
_UINT64_LIMIT = 1 << 64
_INT64_MIN = -(1 << 63)
_MAX_FIELD_NUMBER = (1 << 29) - 1


def wire_type_name(wire_type: int) -> str:
    return _WIRE_NAMES.get(wire_type, f"invalid wire type {wire_type}")


class WireReader:
    """A cursor over one message, ``buf[start:end]``, that checks every length it is given.

    ``path`` names the message in error messages (``NetParameter.layer[3].blobs[0]``);
    ``depth`` is its nesting level, at most ``MAX_DEPTH``.
    """

    def __init__(self, buf, start: int = 0, end: int = None, *, path: str = "message",
                 depth: int = 0):
        self._buf = buf if isinstance(buf, memoryview) else memoryview(buf)
        if self._buf.ndim != 1 or self._buf.itemsize != 1:
            self._buf = self._buf.cast("B")
        self.pos = start
        self.end = len(self._buf) if end is None else end
        if not 0 <= self.pos <= self.end <= len(self._buf):
            raise ValueError(f"WireReader range {start}..{end} outside a {len(self._buf)}-byte "
                             "buffer")
        self.path = path
        self.depth = depth
        if depth > MAX_DEPTH:
            self.error(f"messages nested deeper than {MAX_DEPTH} levels")

    # -- errors ------------------------------------------------------------------------------
    def error(self, message: str, offset: int = None):
        offset = self.pos if offset is None else offset
        raise CaffeFormatError(f"{message} (byte {offset}, in {self.path})")

    def _need(self, count: int, what: str, offset: int = None):
        """Fail unless ``count`` bytes remain; done before any slice or allocation."""
        offset = self.pos if offset is None else offset
        remaining = self.end - offset
        if count > remaining:
            self.error(f"truncated {what}: needs {count} bytes, {remaining} remain", offset)

    # -- scalars -----------------------------------------------------------------------------
    def at_end(self) -> bool:
        return self.pos >= self.end

    def read_varint(self, what: str = "varint") -> int:
        """An unsigned varint, 0 .. 2**64 - 1."""
        start = self.pos
        value = 0
        for index in range(MAX_VARINT_BYTES):
            if self.pos >= self.end:
                self.error(f"truncated {what}", start)
            byte = self._buf[self.pos]
            self.pos += 1
            value |= (byte & 0x7F) << (7 * index)
            if byte < 0x80:
                if value >= _UINT64_LIMIT:
                    self.error(f"{what} does not fit in 64 bits", start)
                return value
        self.error(f"{what} longer than {MAX_VARINT_BYTES} bytes", start)

    def read_int64(self, what: str = "int64") -> int:
        """A signed varint: negative values are stored as 64-bit two's complement."""
        value = self.read_varint(what)
        return value - _UINT64_LIMIT if value >= 1 << 63 else value

    def read_int32(self, what: str = "int32") -> int:
        """``int32`` keeps the low 32 bits of the varint, as protobuf parsers do."""
        value = self.read_varint(what) & 0xFFFFFFFF
        return value - (1 << 32) if value >= 1 << 31 else value

    def read_tag(self) -> Tuple[int, int]:
        """``(field_number, wire_type)`` of the next field."""
        start = self.pos
        tag = self.read_varint("field tag")
        field_number, wire_type = tag >> 3, tag & 7
        if field_number == 0 or field_number > _MAX_FIELD_NUMBER:
            self.error(f"invalid field number {field_number}", start)
        if wire_type not in _WIRE_NAMES:
            self.error(f"field {field_number} has invalid wire type {wire_type}", start)
        return field_number, wire_type

    def read_fixed(self, width: int, what: str) -> memoryview:
        self._need(width, what)
        view = self._buf[self.pos:self.pos + width]
        self.pos += width
        return view

    def read_length_delimited(self, what: str) -> Tuple[int, int]:
        """The ``(start, end)`` byte range of a length-delimited payload, checked to be present."""
        length = self.read_varint(f"length of {what}")
        self._need(length, what)
        start = self.pos
        self.pos += length
        return start, self.pos

    def read_bytes(self, what: str) -> memoryview:
        start, end = self.read_length_delimited(what)
        return self._buf[start:end]

    def read_string(self, what: str) -> str:
        raw = self.read_bytes(what)
        try:
            return bytes(raw).decode("utf-8")
        except UnicodeDecodeError:
            self.error(f"{what} is not UTF-8 text", self.pos - len(raw))

    def read_message(self, path: str) -> "WireReader":
        """A reader over the sub-message that follows (its fields have not been read)."""
        start, end = self.read_length_delimited(path)
        return WireReader(self._buf, start, end, path=path, depth=self.depth + 1)

    # -- repeated scalars, packed or not -----------------------------------------------------
    def read_repeated_fixed(self, field_number: int, wire_type: int, dtype: str,
                            what: str) -> np.ndarray:
        """Values of a repeated ``float`` (``dtype`` ``'<f4'``) or ``double`` (``'<f8'``) field.

        Call it right after ``read_tag`` returned ``(field_number, wire_type)``. Packed
        (wire type 2): one length-delimited block. Unpacked (wire type 5 or 1): this value and
        every directly following value of the same field, consumed as one run. Returns a
        read-only 1-D array (the view of a packed block shares the file's memory).
        """
        dtype = np.dtype(dtype)
        width = dtype.itemsize
        element_wire_type = WIRE_FIXED32 if width == 4 else WIRE_FIXED64
        if wire_type == WIRE_LENGTH_DELIMITED:
            start, end = self.read_length_delimited(what)
            if (end - start) % width:
                self.error(f"packed {what} has {end - start} bytes, not a multiple of {width}",
                           start)
            return np.frombuffer(self._buf, dtype=dtype, count=(end - start) // width,
                                 offset=start)
        if wire_type != element_wire_type:
            self.error(f"{what} (field {field_number}) has wire type "
                       f"{wire_type_name(wire_type)}, expected "
                       f"{wire_type_name(element_wire_type)} or packed")
        return self._read_unpacked_run(encode_tag(field_number, wire_type), dtype, what)

    def _read_unpacked_run(self, tag: bytes, dtype: np.dtype, what: str) -> np.ndarray:
        width = dtype.itemsize
        self._need(width, what)
        first = np.frombuffer(self._buf, dtype=dtype, count=1, offset=self.pos)
        self.pos += width
        # Each further value is ``tag + value``; scan tag positions with numpy in chunks
        # that double in size, so a long run costs O(n) and a short one stays cheap.
        stride = len(tag) + width
        tag_array = np.frombuffer(tag, dtype=np.uint8)
        run_start, count, chunk = self.pos, 0, 64
        while True:
            offset = run_start + count * stride
            rows = min(chunk, (self.end - offset) // stride)
            if rows <= 0:
                break
            block = np.frombuffer(self._buf, dtype=np.uint8, count=rows * stride,
                                  offset=offset).reshape(rows, stride)
            mismatch = np.flatnonzero((block[:, :len(tag)] != tag_array).any(axis=1))
            if mismatch.size:
                count += int(mismatch[0])
                break
            count += rows
            chunk *= 2
        if count == 0:
            return first
        rest = np.frombuffer(self._buf, dtype=np.uint8, count=count * stride,
                             offset=run_start).reshape(count, stride)[:, len(tag):]
        self.pos = run_start + count * stride
        values = np.empty(count + 1, dtype=dtype)
        values[0] = first[0]
        values[1:] = np.ascontiguousarray(rest).view(dtype).reshape(count)
        return values

    def read_repeated_varint(self, field_number: int, wire_type: int, max_count: int,
                             what: str) -> List[int]:
        """Signed 64-bit values of a repeated ``int64`` field, packed (wire type 2) or one
        unpacked value (wire type 0). More than ``max_count`` values in one packed block fail."""
        if wire_type == WIRE_VARINT:
            return [self.read_int64(what)]
        if wire_type != WIRE_LENGTH_DELIMITED:
            self.error(f"{what} (field {field_number}) has wire type "
                       f"{wire_type_name(wire_type)}, expected varint or packed")
        start, end = self.read_length_delimited(what)
        packed = WireReader(self._buf, start, end, path=f"{self.path}.{what}", depth=self.depth)
        values = []
        while not packed.at_end():
            if len(values) == max_count:
                packed.error(f"packed {what} has more than {max_count} values")
            values.append(packed.read_int64(what))
        return values

    # -- unknown fields ----------------------------------------------------------------------
    def skip(self, field_number: int, wire_type: int):
        """Skip the payload of a field whose tag was just read, by its wire type alone."""
        if wire_type == WIRE_VARINT:
            self.read_varint(f"field {field_number}")
        elif wire_type == WIRE_FIXED64:
            self.read_fixed(8, f"field {field_number}")
        elif wire_type == WIRE_FIXED32:
            self.read_fixed(4, f"field {field_number}")
        elif wire_type == WIRE_LENGTH_DELIMITED:
            self.read_length_delimited(f"field {field_number}")
        elif wire_type == WIRE_START_GROUP:
            self._skip_group(field_number)
        else:
            self.error(f"end-group tag of field {field_number} without a matching start-group")

    def _skip_group(self, field_number: int):
        """Skip to the end-group tag matching ``field_number``; nested groups on a stack, not by
        recursion, at most ``MAX_GROUP_DEPTH`` deep."""
        open_groups = [field_number]
        while open_groups:
            if self.at_end():
                self.error(f"group of field {open_groups[-1]} is not closed")
            inner_field, inner_wire_type = self.read_tag()
            if inner_wire_type == WIRE_START_GROUP:
                if len(open_groups) == MAX_GROUP_DEPTH:
                    self.error(f"groups nested deeper than {MAX_GROUP_DEPTH} levels")
                open_groups.append(inner_field)
            elif inner_wire_type == WIRE_END_GROUP:
                if inner_field != open_groups[-1]:
                    self.error(f"end-group tag of field {inner_field} closes the group of "
                               f"field {open_groups[-1]}")
                open_groups.pop()
            else:
                self.skip(inner_field, inner_wire_type)


# -- writing ---------------------------------------------------------------------------------
def encode_varint(value: int) -> bytes:
    """Varint bytes of ``value`` in ``-2**63 .. 2**64 - 1`` (negatives as int64 two's
    complement, 10 bytes, as protobuf writes negative ``int32``/``int64``)."""
    if not _INT64_MIN <= value < _UINT64_LIMIT:
        raise ValueError(f"varint value {value} outside -2**63 .. 2**64-1")
    if value < 0:
        value += _UINT64_LIMIT
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def encode_tag(field_number: int, wire_type: int) -> bytes:
    if not 1 <= field_number <= _MAX_FIELD_NUMBER or wire_type not in _WIRE_NAMES:
        raise ValueError(f"invalid field number {field_number} / wire type {wire_type}")
    return encode_varint(field_number << 3 | wire_type)


class MessageWriter:
    """Builds one message as a list of byte chunks; sub-messages are spliced in by reference
    (their length prefix is known from ``size``), so a 150 MB net is copied once, in
    ``to_bytes``."""

    def __init__(self):
        self.chunks = []
        self.size = 0

    def _append(self, chunk):
        chunk = memoryview(chunk).cast("B")
        self.chunks.append(chunk)
        self.size += len(chunk)

    def raw(self, data: bytes):
        """Bytes appended as they are (tests use it for unknown or malformed fields)."""
        self._append(data)

    def varint(self, field_number: int, value: int):
        self._append(encode_tag(field_number, WIRE_VARINT) + encode_varint(value))

    def length_delimited(self, field_number: int, payload: bytes):
        self._append(encode_tag(field_number, WIRE_LENGTH_DELIMITED)
                     + encode_varint(len(payload)))
        self._append(payload)

    def string(self, field_number: int, text: str):
        self.length_delimited(field_number, text.encode("utf-8"))

    def message(self, field_number: int, sub: "MessageWriter"):
        self._append(encode_tag(field_number, WIRE_LENGTH_DELIMITED) + encode_varint(sub.size))
        self.chunks.extend(sub.chunks)
        self.size += sub.size

    def packed_fixed(self, field_number: int, values: np.ndarray, dtype: str):
        """A repeated float/double field as one packed block (``dtype`` ``'<f4'``/``'<f8'``)."""
        data = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
        self._append(encode_tag(field_number, WIRE_LENGTH_DELIMITED)
                     + encode_varint(data.nbytes))
        self._append(data)

    def unpacked_fixed(self, field_number: int, values: np.ndarray, dtype: str):
        """A repeated float/double field as one ``tag + value`` per element."""
        data = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
        width = data.dtype.itemsize
        tag = encode_tag(field_number, WIRE_FIXED32 if width == 4 else WIRE_FIXED64)
        rows = np.empty((data.size, len(tag) + width), dtype=np.uint8)
        rows[:, :len(tag)] = np.frombuffer(tag, dtype=np.uint8)
        rows[:, len(tag):] = data.view(np.uint8).reshape(data.size, width)
        self._append(rows.reshape(-1))

    def packed_varints(self, field_number: int, values: Sequence[int]):
        self.length_delimited(field_number, b"".join(encode_varint(v) for v in values))

    def unpacked_varints(self, field_number: int, values: Sequence[int]):
        for value in values:
            self.varint(field_number, value)

    def to_bytes(self) -> bytes:
        return b"".join(self.chunks)
