"""A model file is untrusted input: truncated and bit-flipped caffemodels either load or raise
our own errors (CaffeFormatError, BlobMismatchError) - no other exception, no hang."""
import numpy as np
import pytest

from zole.caffe.caffemodel import decode_caffemodel, encode_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.mapping import caffe_net_from_state_dict, state_dict_from_caffe
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet
from zole.caffe.protobuf_wire import MessageWriter
from zole.checkpoint import load_any
from zole.models import build_model

SEED = 20180618
EXPECTED = {"conv1.weight": (2, 3, 1, 1), "conv1.bias": (2,), "deconv1.weight": (2, 1, 2, 2),
            "deconv1.bias": (1,), "mean": (1, 3, 1, 1)}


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


def _mutations(data: bytes, rng: np.random.Generator, count: int, focus: int = None):
    """``count`` truncations and ``count`` copies with 1 to 4 flipped bits (within the first
    ``focus`` bytes when given)."""
    for cut in rng.integers(0, len(data), count):
        yield data[:cut]
    for _ in range(count):
        mutated = bytearray(data)
        for position in rng.integers(0, focus or len(data), rng.integers(1, 5)):
            mutated[position] ^= 1 << int(rng.integers(0, 8))
        yield bytes(mutated)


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


def test_small_dispnetc_file_loads_or_raises_our_errors(tmp_path):
    rng = np.random.default_rng(SEED + 1)
    model = build_model("DispNetC", width=0.125)
    layers = [(name, caffe_type) for name, caffe_type, _ in model.caffe_layers()]
    data = encode_caffemodel(caffe_net_from_state_dict(model.state_dict(), layers,
                                                       per_pixel_mean_hw=(2, 2)))
    path = tmp_path / "fuzz.caffemodel"
    outcomes = {"loaded": 0, "format": 0, "mismatch": 0}
    for index, mutated in enumerate(_mutations(data, rng, count=30, focus=4096)):
        path.write_bytes(mutated)
        try:
            load_any(path)
            outcomes["loaded"] += 1
        except CaffeFormatError as error:
            assert str(path) in str(error)
            outcomes["format"] += 1
        except BlobMismatchError:
            outcomes["mismatch"] += 1
    assert sum(outcomes.values()) == 60
    assert outcomes["format"] > 0 and outcomes["loaded"] + outcomes["mismatch"] > 0, outcomes


@pytest.mark.parametrize("data, message", [
    (b"\x0a" + b"\xff" * 8 + b"\x7f", "needs 9223372036854775807 bytes"),  # name: 2**63-1 bytes
    (b"\xa2\x06" + b"\x80" * 10 + b"\x01", "longer than 10 bytes"),        # 11-byte length
    (b"\xa2\x06\x04\x3a\x05\x28\x00", r"needs 5 bytes, 2 remain"),       # blob beyond its layer
])
def test_hostile_lengths_fail_fast(data, message):
    with pytest.raises(CaffeFormatError, match=message):
        decode_caffemodel(data)
