"""zole.zoom: the numpy Resample against PyTorch's (antialias when shrinking, bilinear when
enlarging, both, one axis kept), the rescaled operator for tensors and arrays alike, and its
argument checks."""
import numpy as np
import pytest
import torch

from zole.cli import UserError
from zole.zoom import check_zoom, resample, rescaled, seen_size, zoomed_size

# (input shape, output size): shrink (antialias) and enlarge (bilinear) at the zooms of eq. (1),
# one axis shrinking while the other grows, one axis kept, a non-integer ratio, a batch.
SIZES = [((1, 1, 750, 1112), (500, 741)), ((1, 3, 1000, 1482), (500, 741)),
         ((2, 3, 101, 77), (60, 45)), ((1, 3, 500, 741), (750, 1112)),
         ((1, 1, 500, 741), (1000, 1482)), ((2, 3, 100, 141), (128, 192)),
         ((1, 3, 120, 150), (90, 210)), ((1, 1, 60, 90), (60, 45)), ((1, 3, 60, 90), (81, 90))]


@pytest.fixture
def two_threads():
    """PyTorch's generic bilinear kernel for images too (see tests/onnx/conftest.py)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("shape, size", SIZES)
@pytest.mark.parametrize("values", ["uint8", "float"])
def test_numpy_resample_is_pytorchs(two_threads, shape, size, values):
    rng = np.random.default_rng(sum(shape) + size[0])
    x = (rng.random(shape) * 255).astype(np.float32)
    if values == "uint8":
        x = np.rint(x)
    expected = resample(torch.from_numpy(x), size).contiguous().numpy()
    got = resample(x, size)
    assert got.shape == (*shape[:2], *size) and got.dtype == np.float32
    assert np.abs(got - x.mean()).max() > 10  # not a constant
    # ATen's taps and weights, summed in its order: the same float32 values
    np.testing.assert_array_equal(got, expected)


def test_numpy_resample_is_close_to_every_pytorch_kernel():
    """On one thread PyTorch enlarges images with its channels-last kernel (and any output of
    H + W <= 128 too), and it sums more than 5 antialias taps (shrinking by more than 2) in
    its own way: a float rounding from the numpy values."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(0)
        for shape, size in (((1, 3, 50, 70), (75, 105)), ((2, 1, 37, 50), (64, 20)),
                            ((2, 3, 101, 77), (40, 33)), ((1, 1, 300, 300), (100, 300))):
            x = (rng.random(shape) * 255).astype(np.float32)
            expected = resample(torch.from_numpy(x), size).contiguous().numpy()
            np.testing.assert_allclose(resample(x, size), expected, rtol=0, atol=1e-4)
    finally:
        torch.set_num_threads(threads)


def _naive_triangle(x: np.ndarray, size_out: int) -> np.ndarray:
    """Caffe's antialiased LINEAR Resample of the last axis, in float64, from its definition:
    output i is centred at c = f (i + 0.5), f = in / out, and weighs input j by the triangle
    max(0, 1 - |j + 0.5 - c| / max(f, 1)), normalised over the inputs."""
    size_in = x.shape[-1]
    f = size_in / size_out
    support = max(f, 1.0)
    out = np.zeros((*x.shape[:-1], size_out))
    for i in range(size_out):
        c = f * (i + 0.5)
        weights = np.array([max(0.0, 1 - abs(j + 0.5 - c) / support) for j in range(size_in)])
        out[..., i] = (x * weights).sum(-1) / weights.sum()
    return out


@pytest.mark.parametrize("size_in, size_out", [(30, 20), (45, 15), (31, 8), (20, 30)])
def test_numpy_resample_is_the_triangle_filter(size_in, size_out):
    x = np.random.default_rng(size_in).random((2, 5, size_in)).astype(np.float32) * 255
    if size_out > size_in:  # enlarging is bilinear, align_corners=False (source clamped at 0)
        src = np.clip((np.arange(size_out) + 0.5) * size_in / size_out - 0.5, 0, size_in - 1)
        low = np.floor(src).astype(int)
        high = np.minimum(low + 1, size_in - 1)
        expected = x[..., low] * (1 - (src - low)) + x[..., high] * (src - low)
    else:
        expected = _naive_triangle(x.astype(np.float64), size_out)
    np.testing.assert_allclose(resample(x, (5, size_out)), expected, rtol=0, atol=1e-3)


def test_resample_keeps_an_input_of_the_size_and_refuses_other_types():
    x = np.zeros((1, 1, 4, 6), np.float32)
    assert resample(x, (4, 6)) is x
    with pytest.raises(TypeError, match="torch tensor or a numpy array"):
        resample([[0.0]], (2, 2))
    with pytest.raises(ValueError, match="float .* array"):
        resample(np.zeros((4, 6), np.int32), (2, 3))


def _constant(value):
    """A predictor of ``value`` px everywhere, whatever it is fed (tensors or arrays)."""
    def predict(left, right):
        shape = (left.shape[0], 1, *left.shape[-2:])
        if isinstance(left, np.ndarray):
            return np.full(shape, value, np.float32)
        return torch.full(shape, float(value))
    return predict


@pytest.mark.parametrize("array", [torch.rand, lambda *shape: np.random.rand(*shape)])
def test_rescaled_brings_the_disparity_back(array):
    left = right = array(2, 3, 20, 30) * 255
    assert np.allclose(rescaled(_constant(6.0), zoom=2.0)(left, right), 3.0)
    at_resolution = rescaled(_constant(6.0), resolution=(40, 90))(left, right)
    assert at_resolution.shape == (2, 1, 20, 30)
    assert np.allclose(at_resolution, 6.0 * 30 / 90)
    at_scale = rescaled(_constant(6.0), scale=1.5)(left, right)  # fed 30 x 45
    assert np.allclose(at_scale, 6.0 * 30 / 45)
    # the zoom at the resolution: 40 x 90 -> 80 x 180, disparity / 2, then x 30 / 90
    both = rescaled(_constant(6.0), zoom=2.0, resolution=(40, 90))(left, right)
    assert np.allclose(both, 6.0 / 2 * 30 / 90)


def test_rescaled_feeds_the_sizes_seen_size_names():
    seen = []

    def record(left, right):
        seen.append(tuple(left.shape[-2:]))
        return _constant(1.0)(left, right)

    pair = (torch.zeros(1, 3, 50, 75),) * 2
    for zoom, resolution, scale in ((1.5, None, 1.0), (1.0, (64, 96), 1.0), (2.0, (64, 96), 1.0),
                                    (1.25, None, 4 / 3)):
        rescaled(record, zoom, resolution, scale)(*pair)
        assert seen.pop() == seen_size(50, 75, zoom, resolution, scale)
    assert seen_size(50, 75, 1.5) == zoomed_size(50, 75, 1.5) == (75, 112)


def test_rescaled_checks_its_arguments_once():
    plain = _constant(1.0)
    assert rescaled(plain) is plain  # nothing to resample
    for bad in (0, -1.5, float("nan"), float("inf"), True, "2"):
        with pytest.raises(UserError, match="zoom must be a positive finite number"):
            rescaled(plain, zoom=bad)
        with pytest.raises(UserError, match="scale must be a positive finite number"):
            rescaled(plain, scale=bad)
    for bad in ((0, 64), (64,), (64.0, 64), "64x64"):
        with pytest.raises(UserError, match="resolution must be two positive ints"):
            rescaled(plain, resolution=bad)
    with pytest.raises(UserError, match="not both"):
        rescaled(plain, resolution=(64, 64), scale=1.5)
    assert check_zoom(2) == 2.0 and isinstance(check_zoom(2), float)
