"""A model file is untrusted input. Fuzzed caffemodels - truncated, bit-flipped, with corrupted
length fields - either convert to the model their bytes hold or end in one line of our own
errors (CaffeFormatError, BlobMismatchError, CheckpointError), in bounded time: no other
exception, no hang."""
import dataclasses
import signal
import time

import numpy as np
import pytest
import torch

from zole.caffe.caffemodel import decode_caffemodel, encode_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.mapping import caffe_net_from_state_dict, state_dict_from_caffe
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet
from zole.caffe.protobuf_wire import MessageWriter
from zole.checkpoint import CheckpointError, convert_checkpoint, read_checkpoint
from zole.models import build_model

SEED = 20180618
EXPECTED = {"conv1.weight": (2, 3, 1, 1), "conv1.bias": (2,), "deconv1.weight": (2, 1, 2, 2),
            "deconv1.bias": (1,), "mean": (2, 3, 1, 1)}
OUR_ERRORS = (CaffeFormatError, BlobMismatchError, CheckpointError)
# conv1 with 2 channels: the smallest DispNetC a .caffemodel can name (width = channels / 64).
FUZZ_WIDTH = 2 / 64
# Seconds one conversion of the ~240 kB file may take: a clean one takes 0.1 s on 2 busy cores.
CASE_BOUND_S = 5.0
# A case still running after this long is a hang: it is stopped and fails the test.
HANG_S = 20.0


def _synthetic_seeds():
    """Small NetParameters that exercise every encoding, so that flips land on structure."""
    rng = np.random.default_rng(SEED)
    net = CaffeNet(name="fuzz", layers=[
        CaffeLayer("img0s_aug", "DataAugmentation", [
            CaffeBlob(np.ones((1, 1, 1, 1), np.float32)),
            CaffeBlob(rng.random((1, 3, 2, 2), dtype=np.float32)),
            CaffeBlob(rng.random((1, 3, 1, 1), dtype=np.float32))]),
        CaffeLayer("conv1", "Convolution", [CaffeBlob(rng.random((2, 3, 1, 1), dtype=np.float32)),
                                            CaffeBlob(rng.random(2, dtype=np.float32))],
                   ["img0"], ["conv1"]),
        CaffeLayer("ReLU1", "ReLU", [], ["conv1"], ["conv1"]),
        CaffeLayer("deconv1", "Deconvolution", [
            CaffeBlob(rng.random((2, 1, 2, 2), dtype=np.float32)),
            CaffeBlob(np.zeros(1, np.float32))], ["conv1"], ["deconv1"]),
    ])
    seeds = [encode_caffemodel(net, **options) for options in (
        {}, {"v1": False, "packed": False}, {"double": True}, {"legacy_shape": True},
        {"double": True, "packed": False, "legacy_shape": True})]
    net.layers[0].type = "V1_1001"
    seeds.append(encode_caffemodel(net, v1=True))
    # Unknown fields of all five wire types, a group among them.
    unknown = MessageWriter()
    unknown.raw(b"\xc8\x3e\x05\xd1\x3e" + bytes(8) + b"\xda\x3e\x02ab\xe3\x3e\x08\x01\xe4\x3e"
                b"\xed\x3e" + bytes(4))
    seeds.append(unknown.to_bytes() + seeds[0])
    return seeds


def _mutations(data: bytes, rng: np.random.Generator, count: int):
    """``count`` truncations and ``count`` copies with 1 to 4 flipped bits."""
    for cut in rng.integers(0, len(data), count):
        yield data[:cut]
    for _ in range(count):
        yield _flip_bits(data, rng, rng.integers(0, len(data), rng.integers(1, 5)))


def _flip_bits(data: bytes, rng: np.random.Generator, positions) -> bytes:
    mutated = bytearray(data)
    for position in positions:
        mutated[position] ^= 1 << int(rng.integers(0, 8))
    return bytes(mutated)


def test_synthetic_nets_load_or_raise_our_errors():
    rng = np.random.default_rng(SEED)
    outcomes = {"loaded": 0, "format": 0, "mismatch": 0}
    for seed in _synthetic_seeds():
        for data in _mutations(seed, rng, count=25):
            try:
                state_dict_from_caffe(decode_caffemodel(data), EXPECTED)
                outcomes["loaded"] += 1
            except CaffeFormatError:
                outcomes["format"] += 1
            except BlobMismatchError:
                outcomes["mismatch"] += 1
    assert sum(outcomes.values()) == 7 * 50
    # The mutations reach every outcome, so the test does exercise the error paths.
    assert min(outcomes.values()) > 0, outcomes


# -- a small DispNetC, converted as tools/convert_checkpoint.py converts it ----------------------
# Which length-delimited fields of a Caffe file are sub-messages (the rest: strings, packed
# values). Written out here from caffe.proto, independently of zole.caffe.caffemodel.
_SUB_MESSAGES = {
    "net": {100: "layer", 2: "v1_layer"},
    "layer": {7: "blob"},
    "v1_layer": {6: "blob"},
    "blob": {7: "shape"},
    "shape": {},
}
_PACKED_FLOATS = {("blob", 5), ("blob", 8)}  # data, double_data: weight values


def _varint(data: bytes, position: int):
    value, shift = 0, 0
    while True:
        byte = data[position]
        value |= (byte & 0x7F) << shift
        position += 1
        shift += 7
        if byte < 0x80:
            return value, position


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while value >= 0x80:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    return bytes(out + bytes([value]))


def _scan(data: bytes, start: int, end: int, kind: str, lengths: list, values: list):
    """Every length field of the well-formed message ``data[start:end]``, as (offset, size in
    bytes, value), and the byte ranges of weight values (a packed block; an unpacked value
    with its tag)."""
    position = start
    while position < end:
        tag_at = position
        tag, position = _varint(data, position)
        field, wire_type = tag >> 3, tag & 7
        if wire_type == 0:
            _, position = _varint(data, position)
        elif wire_type in (1, 5):  # an unpacked double / float
            width = 8 if wire_type == 1 else 4
            if (kind, field) in _PACKED_FLOATS:
                values.append((tag_at, position + width))  # its tag counts as value bytes
            position += width
        else:
            assert wire_type == 2, (kind, field, wire_type)
            length_at = position
            length, position = _varint(data, position)
            lengths.append((length_at, position - length_at, length))
            if field in _SUB_MESSAGES[kind]:
                _scan(data, position, position + length, _SUB_MESSAGES[kind][field], lengths,
                      values)
            elif (kind, field) in _PACKED_FLOATS:
                values.append((position, position + length))
            position += length


def _corrupt_length(data: bytes, field, rng: np.random.Generator) -> bytes:
    """``data`` with one length field replaced: off by a little, zero, huge (up to 2**64 - 1,
    ten bytes), over-long (a valid varint of the same value padded with 0x80 bytes) or cut
    (its last byte gets a continuation bit and swallows the next one)."""
    offset, size, value = field
    choice = int(rng.integers(0, 9))
    if choice == 8:
        return data[:offset + size - 1] + bytes([data[offset + size - 1] | 0x80]) + \
            data[offset + size:]
    if choice == 7:
        encoded = bytearray(_encode_varint(value))
        encoded[-1] |= 0x80
        replacement = bytes(encoded) + b"\x80" * int(rng.integers(0, 3)) + b"\x00"
    else:
        new_value = [0, max(0, value - 1), value + 1, value + int(rng.integers(2, 64)),
                     2 * value + 1, 2 ** 31 - 1 + value, 2 ** 64 - 1][choice]
        replacement = _encode_varint(new_value)
    return data[:offset] + replacement + data[offset + size:]


def _fuzz_cases(data: bytes, rng: np.random.Generator, *, truncations: int, flips: int,
                structure_flips: int, length_corruptions: int, non_finite: int):
    """(kind, bytes, number of values it may change) of every case. A flipped bit changes at
    most the one value it lands in; a truncated file or a corrupted length that still decodes
    must give the original values."""
    lengths, value_ranges = [], []
    _scan(data, 0, len(data), "net", lengths, values=value_ranges)
    in_values = np.zeros(len(data), dtype=bool)
    for start, end in value_ranges:
        in_values[start:end] = True
    structure = np.flatnonzero(~in_values)  # tags, lengths, names, shapes
    # Cuts anywhere, and just after / inside a length field.
    cuts = list(rng.integers(0, len(data), truncations - truncations // 4))
    for index in rng.choice(len(lengths), truncations // 4, replace=False):
        offset, size, _ = lengths[index]
        cuts.append(offset + int(rng.integers(0, size + 1)))
    for cut in cuts:
        yield "truncation", data[:cut], 0
    for _ in range(flips):
        positions = rng.integers(0, len(data), rng.integers(1, 5))
        yield "bit flip", _flip_bits(data, rng, positions), len(positions)
    for _ in range(structure_flips):
        positions = rng.choice(structure, rng.integers(1, 3))
        yield "structure bit flip", _flip_bits(data, rng, positions), len(positions)
    for index in rng.choice(len(lengths), length_corruptions, replace=False):
        yield "length field", _corrupt_length(data, lengths[index], rng), 0
    # A float32 value made NaN / inf: what a bit flip rarely hits, a diverged training often.
    for _ in range(non_finite):
        start, end = value_ranges[int(rng.integers(0, len(value_ranges)))]
        # the last 4 bytes of an unpacked value; any float of a packed block
        offset = end - 4 * int(rng.integers(1, (end - start) // 4 + 1))
        special = np.array([np.nan, np.inf, -np.inf][int(rng.integers(0, 3))], "<f4").tobytes()
        yield "non-finite value", data[:offset] + special + data[offset + 4:], 1


class _Hang(Exception):
    pass


def _on_alarm(signum, frame):
    raise _Hang(f"a conversion ran for more than {HANG_S} s")


@pytest.fixture(scope="module")
def small_dispnetc():
    torch.manual_seed(SEED)
    model = build_model("DispNetC", width=FUZZ_WIDTH)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.normal_()
        model.mean.copy_(torch.rand(2, 3, 1, 1))
    layers = [(name, caffe_type) for name, caffe_type, _ in model.caffe_layers()]
    return model.state_dict(), caffe_net_from_state_dict(model.state_dict(), layers,
                                                         per_pixel_mean_hw=(2, 2))


@pytest.mark.parametrize("encoding", [{}, {"v1": True, "legacy_shape": True, "packed": False}],
                         ids=["current", "v1-legacy-unpacked"])
def test_fuzzed_dispnetc_files_convert_or_end_in_one_line_of_our_errors(tmp_path, small_dispnetc,
                                                                        encoding):
    reference, net = small_dispnetc
    if encoding.get("v1"):  # DataAugmentation has no V1 enum value
        net = CaffeNet(net.name, [dataclasses.replace(layer, type="V1_1001")
                                  if layer.type == "DataAugmentation" else layer
                                  for layer in net.layers])
    data = encode_caffemodel(net, **encoding)
    rng = np.random.default_rng(SEED + len(data))
    source, destination = tmp_path / "fuzz.caffemodel", tmp_path / "fuzz.pt"
    outcomes = {"converted": 0, "CaffeFormatError": 0, "BlobMismatchError": 0,
                "NonFiniteWeightsError": 0}
    slowest = 0.0
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    try:
        cases = _fuzz_cases(data, rng, truncations=80, flips=50, structure_flips=60,
                            length_corruptions=60, non_finite=10)
        for index, (kind, mutated, changed) in enumerate(cases):
            source.write_bytes(mutated)
            where = f"case {index} ({kind})"
            start = time.perf_counter()
            signal.setitimer(signal.ITIMER_REAL, HANG_S)
            try:
                convert_checkpoint(source, destination)
            except OUR_ERRORS as error:
                message = str(error)
                assert "\n" not in message and str(source) in message, (where, message)
                assert not destination.exists(), where
                outcomes[type(error).__name__] += 1
            else:
                _assert_correct(read_checkpoint(destination)["state_dict"], reference, changed,
                                where)
                destination.unlink()
                outcomes["converted"] += 1
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            slowest = max(slowest, time.perf_counter() - start)
    finally:
        signal.signal(signal.SIGALRM, previous)
    assert sum(outcomes.values()) == 260  # x 2 encodings: 520 fuzzed files
    assert slowest < CASE_BOUND_S, f"the slowest case took {slowest:.1f} s"
    # Every outcome occurs: the cases do reach the decoder's and the mapping's error paths.
    assert min(outcomes.values()) > 0, outcomes


def _assert_correct(state_dict, reference, changed, where: str):
    """A converted file is the model its bytes hold: every tensor of the right shape, finite,
    and equal to the original except for the values a flipped bit landed in."""
    assert set(state_dict) == set(reference), where
    differing = 0
    for key, tensor in reference.items():
        got = state_dict[key]
        assert got.shape == tensor.shape and got.dtype == tensor.dtype, (where, key)
        assert torch.isfinite(got).all(), (where, key)
        differing += int((got != tensor).sum())
    assert differing <= changed, (where, differing, changed)


@pytest.mark.parametrize("data, message", [
    (b"\x0a" + b"\xff" * 8 + b"\x7f", "needs 9223372036854775807 bytes"),  # name: 2**63-1 bytes
    (b"\xa2\x06" + b"\x80" * 10 + b"\x01", "longer than 10 bytes"),        # 11-byte length
    (b"\xa2\x06\x04\x3a\x05\x28\x00", r"needs 5 bytes, 2 remain"),       # blob beyond its layer
])
def test_hostile_lengths_fail_fast(data, message):
    with pytest.raises(CaffeFormatError, match=message):
        decode_caffemodel(data)
