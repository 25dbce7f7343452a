"""Tests of GraphLaplacianLayer in the manner of Caffe's layer tests (test_<x>_layer.cpp).

Every fast backend is compared with graph_laplacian_reference (dense L = D - A per patch), which
is itself checked against a 2 x 2 patch worked out by hand below.
"""
import math

import pytest
import torch

import layers
from layers.graph_laplacian import (
    BACKENDS,
    GraphLaplacianLayer,
    _common,
    _torch_common,
    exemplars,
    graph_laplacian_loss,
    graph_laplacian_reference,
    numba_cpu,
    offsets,
    resolve_backend,
    torch_sweeps,
    windows,
)

RTOL = {torch.float32: 1e-5, torch.float64: 1e-10}


def _scene(batch, height, width, dtype, gray=False, seed=0):
    """Small piecewise-planar disparity with a textured left image, like a real crop.

    Returns pred, left, curr, fine: curr is a blurred copy with smooth artefacts, fine the
    "ground truth" with a little noise, pred a noisy version of curr.
    """
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    disparity = torch.empty(batch, 1, height, width, dtype=dtype)
    image = torch.empty(batch, 3, height, width, dtype=dtype)
    for b in range(batch):
        disparity[b, 0] = 10 + 0.05 * x + 0.1 * y
        image[b] = torch.rand(3, 1, 1, generator=g, dtype=dtype) * 200 + 20
        for _ in range(4):
            scale = torch.tensor([height, width, 8, 8], dtype=dtype)
            cy, cx, ry, rx = (torch.rand(4, generator=g, dtype=dtype) * scale).tolist()
            inside = ((y - cy).abs() <= ry + 2) & ((x - cx).abs() <= rx + 2)
            near = 20 + 40 * torch.rand((), generator=g, dtype=dtype)
            disparity[b, 0] = torch.where(inside, near, disparity[b, 0])
            image[b] = torch.where(inside, torch.rand(3, 1, 1, generator=g, dtype=dtype) * 200 + 20, image[b])
    left = (image + 3 * torch.randn(image.shape, generator=g, dtype=dtype)).clamp(0, 255)
    if gray:
        left = left.mean(dim=1, keepdim=True)
    padded = torch.nn.functional.pad(disparity, (2, 2, 2, 2), mode="replicate")
    blur = torch.nn.functional.avg_pool2d(padded, 5, stride=1)
    curr = blur + 2 * torch.sin(x / 3) * torch.cos(y / 4)
    fine = disparity + 0.3 * torch.randn(disparity.shape, generator=g, dtype=dtype)
    pred = curr + 0.5 * torch.randn(curr.shape, generator=g, dtype=dtype)
    return pred, left, curr, fine


def _loss_and_grad(function, pred, left, curr, fine, **params):
    pred = pred.clone().requires_grad_(True)
    loss = function(pred, left, curr, fine, **params)
    loss.backward()
    return loss.detach(), pred.grad


CONFIGS = [
    # batch, height, width, patch_size, min_degree, gray, extra parameters
    (2, 23, 27, 5, 4, False, {}),
    (1, 41, 42, 20, 4, False, {}),
    (2, 13, 18, 4, 8, True, {"alpha": 0.5, "w_left": 0.1, "w_curr": 1.3, "w_fine": 0.5}),
    (1, 25, 41, 20, 1, False, {"alpha": 0.05}),
    (1, 20, 39, 20, 8, True, {"w_fine": 1.5}),
    (3, 10, 11, 5, 1, False, {"alpha": 1.0, "w_left": 0.0}),
]


needs_numba = pytest.mark.skipif(not numba_cpu.available(), reason="numba is not installed")


@pytest.fixture(params=["offsets", "windows", pytest.param("numba", marks=needs_numba)])
def backend(request):
    """Each test below runs with each fast backend: both torch sweeps (backend "torch" picks one
    of them per call, see test_torch_backend_is_the_sweep_the_cost_model_picks) and the
    compiled CPU loops (numba; the default on CPU)."""
    return request.param


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch, height, width, patch_size, min_degree, gray, extra", CONFIGS)
def test_forward_and_backward_match_reference(batch, height, width, patch_size, min_degree, gray, extra, dtype,
                                              backend):
    pred, left, curr, fine = _scene(batch, height, width, dtype, gray=gray, seed=batch + height)
    params = dict(patch_size=patch_size, min_degree=min_degree, **extra)
    loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, backend=backend, **params)
    ref_loss, ref_grad = _loss_and_grad(graph_laplacian_reference, pred, left, curr, fine, **params)
    assert loss.dtype == dtype and grad.dtype == dtype
    assert ref_loss > 1.0  # non-trivial: the patches have edges with differing disparities
    torch.testing.assert_close(loss, ref_loss, rtol=RTOL[dtype], atol=0)
    torch.testing.assert_close(grad, ref_grad, rtol=RTOL[dtype], atol=RTOL[dtype] * ref_grad.abs().max().item())
    assert grad.abs().max() > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_saturated_patches_match_reference(dtype, backend):
    # Uniform noise: every eps^2 exceeds the denormal limit, so the fast path needs no exact eps^2
    # and gives the pairs beyond d2_max weight 0, while the reference keeps their denormals.
    g = torch.Generator().manual_seed(3)
    pred, curr, fine = (torch.rand(2, 1, 20, 25, generator=g, dtype=dtype) * 80 for _ in range(3))
    left = torch.rand(2, 3, 20, 25, generator=g, dtype=dtype) * 255
    params = dict(patch_size=10)
    loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, backend=backend, **params)
    ref_loss, ref_grad = _loss_and_grad(graph_laplacian_reference, pred, left, curr, fine, **params)
    assert ref_loss > 0
    torch.testing.assert_close(loss, ref_loss, rtol=RTOL[dtype], atol=0)
    torch.testing.assert_close(grad, ref_grad, rtol=RTOL[dtype], atol=RTOL[dtype] * ref_grad.abs().max().item())


@pytest.mark.parametrize("near_radius, seeds, window_slots, step_cost", [
    (2, 2, 1, 20000),  # one patch per window step
    (1, 1, 1 << 18, 0),  # a group per reach: the most groups
    (3, 4, 1 << 18, 10 ** 12),  # one group: every patch swept with the widest window
])
@pytest.mark.parametrize("backend", ["offsets", "windows"])  # numba's: test_cpu_kernel_chunks_and_threads_...
def test_chunking_and_dense_fallback_match_reference(monkeypatch, near_radius, seeds, window_slots, step_cost,
                                                     backend):
    # Tiny chunks exercise the chunk boundaries; min_degree above the certified neighbours of
    # the near neighbourhood forces every vertex through the dense-row fallback. The speed knobs
    # (near radius, seed vertices, window size, grouping cost) must not change the result.
    monkeypatch.setattr(_torch_common, "CHUNK_PATCHES", 3)
    monkeypatch.setattr(_torch_common, "CHUNK_ROWS", 7)
    monkeypatch.setattr(_torch_common, "NEAR_RADIUS", near_radius)
    monkeypatch.setattr(_torch_common, "SEED_VERTICES", seeds)
    monkeypatch.setattr(windows, "WINDOW_SLOTS", window_slots)
    monkeypatch.setattr(windows, "WINDOW_STEP_COST", step_cost)
    pred, left, curr, fine = _scene(2, 26, 31, torch.float64, seed=11)
    for params in (
        dict(patch_size=6, min_degree=4),
        dict(patch_size=6, min_degree=30),
        dict(patch_size=4, min_degree=15),  # complete graph: eps is every vertex's farthest distance
    ):
        loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, backend=backend, **params)
        ref_loss, ref_grad = _loss_and_grad(graph_laplacian_reference, pred, left, curr, fine, **params)
        torch.testing.assert_close(loss, ref_loss, rtol=1e-10, atol=0)
        torch.testing.assert_close(grad, ref_grad, rtol=1e-10, atol=1e-10 * ref_grad.abs().max().item())


def _hand_patch():
    """One 2 x 2 patch, vertices 0 (0,0), 1 (0,1), 2 (1,0), 3 (1,1); only f_left differs.

    With alpha = 0.5 and f_left = (0, 1, 0, 2), d^2 = (f_i - f_j)^2 + 0.5 * l^2:
        d01 = 1 + 0.5 = 1.5   d02 = 0 + 0.5 = 0.5   d03 = 4 + 1 = 5
        d12 = 1 + 1   = 2     d13 = 1 + 0.5 = 1.5   d23 = 4 + 0.5 = 4.5
    """
    gray = torch.tensor([[0.0, 1.0], [0.0, 2.0]], dtype=torch.float64).view(1, 1, 2, 2)
    zeros = torch.zeros(1, 1, 2, 2, dtype=torch.float64)
    pred = torch.tensor([[1.0, 2.0], [4.0, 8.0]], dtype=torch.float64).view(1, 1, 2, 2)
    params = dict(patch_size=2, alpha=0.5, w_left=1.0, w_curr=1.0, w_fine=1.0)
    return pred, gray, zeros, zeros, params


def test_reference_on_hand_checked_patch():
    pred, left, curr, fine, params = _hand_patch()
    e = math.exp
    # min_degree 1: nearest distances 0.5, 1.5, 0.5, 1.5 -> eps^2 = 1.5; edges 01 and 13 sit
    # exactly at eps (ties are edges) and 02 below it.
    w01, w02, w13 = e(-1.5), e(-0.5), e(-1.5)
    expected = w01 * (1 - 2) ** 2 + w02 * (1 - 4) ** 2 + w13 * (2 - 8) ** 2
    # d loss / d s = 2 L s with (L s)_i = sum_j w_ij (s_i - s_j)
    expected_grad = 2 * torch.tensor(
        [[w01 * (1 - 2) + w02 * (1 - 4), w01 * (2 - 1) + w13 * (2 - 8)], [w02 * (4 - 1), w13 * (8 - 2)]],
        dtype=torch.float64,
    ).view(1, 1, 2, 2)
    for function in (graph_laplacian_reference, graph_laplacian_loss):
        loss, grad = _loss_and_grad(function, pred, left, curr, fine, min_degree=1, **params)
        assert loss.item() == pytest.approx(expected, rel=1e-12)
        torch.testing.assert_close(grad, expected_grad, rtol=1e-12, atol=1e-12)
    # min_degree 2: second-nearest distances 1.5, 1.5, 2, 4.5 -> eps^2 = 4.5; every pair but 03.
    expected = expected + e(-2.0) * (2 - 4) ** 2 + e(-4.5) * (4 - 8) ** 2
    for function in (graph_laplacian_reference, graph_laplacian_loss):
        loss, _ = _loss_and_grad(function, pred, left, curr, fine, min_degree=2, **params)
        assert loss.item() == pytest.approx(expected, rel=1e-12)


def test_exemplars_use_bgr_luma_and_weights():
    left = torch.tensor([100.0, 10.0, 1.0], dtype=torch.float64).view(1, 3, 1, 1)  # B, G, R
    curr = torch.full((1, 1, 1, 1), 5.0, dtype=torch.float64)
    fine = torch.full((1, 1, 1, 1), 7.0, dtype=torch.float64)
    f_left, f_curr, f_fine = exemplars(left, curr, fine, 0.3, 1.0, 0.8, torch.float64)
    assert f_left.item() == pytest.approx(0.3 * (0.114 * 100 + 0.587 * 10 + 0.299 * 1))
    assert f_curr.item() == 5.0 and f_fine.item() == pytest.approx(5.6)
    gray, _, _ = exemplars(left[:, :1], curr, fine, 0.3, 1.0, 0.8, torch.float64)
    assert gray.item() == pytest.approx(30.0)


def test_gradcheck_float64(backend):
    pred, left, curr, fine = _scene(1, 9, 8, torch.float64, seed=5)
    pred = pred.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda s: graph_laplacian_loss(s, left, curr, fine, patch_size=4, min_degree=3, backend=backend),
        (pred,),
        eps=1e-6,
        atol=1e-7,
    )


def test_loss_weight_scales_gradient_and_only_pred_gets_one():
    pred, left, curr, fine = _scene(1, 20, 20, torch.float32, seed=7)
    inputs = [t.clone().requires_grad_(True) for t in (pred, left, curr, fine)]
    graph_laplacian_loss(*inputs, patch_size=10).backward()
    unit = inputs[0].grad.clone()
    inputs[0].grad = None
    (3.7 * graph_laplacian_loss(*inputs, patch_size=10)).backward()
    assert torch.equal(inputs[0].grad, unit * 3.7)
    assert unit.abs().max() > 0
    assert all(t.grad is None for t in inputs[1:])


def test_layer_holds_caffe_parameters_and_matches_functional():
    layer = GraphLaplacianLayer()
    held = (layer.patch_size, layer.alpha, layer.w_left, layer.w_curr, layer.w_fine, layer.min_degree)
    assert held == (20, 0.2, 0.3, 1.0, 0.8, 4)
    pred, left, curr, fine = _scene(1, 40, 40, torch.float32, seed=2)
    assert torch.equal(layer(pred, left, curr, fine), graph_laplacian_loss(pred, left, curr, fine))
    custom = GraphLaplacianLayer(patch_size=8, alpha=0.4, w_left=0.2, w_curr=0.9, w_fine=0.7, min_degree=6)
    expected = graph_laplacian_loss(
        pred, left, curr, fine, patch_size=8, alpha=0.4, w_left=0.2, w_curr=0.9, w_fine=0.7, min_degree=6
    )
    assert torch.equal(custom(pred, left, curr, fine), expected)


def _grid():
    axis = torch.arange(20, dtype=torch.float64)
    y, x = torch.meshgrid(axis, axis, indexing="ij")
    return y, x, 1.5 * torch.sin(0.9 * x + 1.7 * y)  # a little image texture


def _patch_loss(pred, left, curr, fine):
    return graph_laplacian_loss(*(t.view(1, 1, 20, 20) for t in (pred, left, curr, fine))).item()


def test_keeps_an_edge_shared_by_left_and_fine_that_curr_lacks():
    """Paper Sec. 4.2, case (i): a boundary in f_fine and f_left but not f_curr is promoted."""
    _, x, texture = _grid()
    left = torch.where(x < 10, 60.0, 180.0) + texture
    fine = torch.where(x < 10, 20.0, 35.0)
    curr = 20.0 + 15.0 * x / 19  # smooth: the current prediction blurs the boundary
    with_edge = _patch_loss(fine, left, curr, fine)
    without_edge = _patch_loss(curr, left, curr, fine)
    assert without_edge > 1.0
    assert with_edge < 0.1 * without_edge


@pytest.mark.parametrize("artefact", ["blob", "step"])
def test_penalises_an_artefact_only_in_curr(artefact):
    """Paper Sec. 4.2, case (ii): a pattern in f_curr alone is penalised on s."""
    y, x, texture = _grid()
    left = 100.0 + 2.0 * x + texture
    fine = 25.0 + 0.3 * x
    if artefact == "blob":
        spurious = 6.0 * torch.exp(-((x - 10) ** 2 + (y - 9) ** 2) / (2 * 3.0**2))
    else:  # a small step: large steps in curr cut the graph (f_curr is an exemplar too)
        spurious = torch.where((x >= 6) & (x < 14) & (y >= 6) & (y < 14), 0.5, 0.0)
    curr = fine + spurious
    copying = _patch_loss(curr, left, curr, fine)
    clean = _patch_loss(fine, left, curr, fine)
    assert clean > 0
    assert copying > 1.05 * clean


@pytest.mark.parametrize("name", ["pred", "left", "curr", "fine"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_nan_or_inf_input_raises(name, bad):
    inputs = dict(zip(("pred", "left", "curr", "fine"), _scene(1, 10, 10, torch.float32)))
    inputs[name] = inputs[name].clone()
    inputs[name][0, 0, 3, 4] = bad
    with pytest.raises(ValueError, match=name):
        graph_laplacian_loss(**inputs, patch_size=5)


@pytest.mark.parametrize("height, width", [(10, 30), (30, 10), (19, 19)])
def test_map_smaller_than_a_patch_gives_zero_loss_and_gradient(height, width):
    pred, left, curr, fine = _scene(2, height, width, torch.float32)
    loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine)
    assert loss.item() == 0.0
    assert grad.shape == pred.shape and not grad.any()
    assert graph_laplacian_reference(pred, left, curr, fine).item() == 0.0


def test_pixels_outside_the_tiling_get_no_loss_and_no_gradient(backend):
    pred, left, curr, fine = _scene(1, 13, 17, torch.float64, seed=4)  # 5 x 5 tiles: 2 x 3 of them
    loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, patch_size=5, backend=backend)
    assert not grad[..., 10:, :].any() and not grad[..., :, 15:].any()
    moved = pred.clone()
    moved[..., 10:, :] += 50
    moved[..., :, 15:] -= 50
    assert graph_laplacian_loss(moved, left, curr, fine, patch_size=5, backend=backend).item() == loss.item()


@pytest.mark.parametrize("alpha", [0.2, 0.0])
def test_constant_patches_are_finite_and_match_reference(alpha, backend):
    # All exemplars constant: d^2 = alpha * l^2, many ties at eps (alpha = 0: every d is 0, so
    # eps = 0 and the graph is complete with unit weights).
    g = torch.Generator().manual_seed(9)
    pred = torch.rand(1, 1, 10, 15, generator=g, dtype=torch.float64) * 10
    left = torch.full((1, 3, 10, 15), 90.0, dtype=torch.float64)
    curr = torch.full((1, 1, 10, 15), 12.0, dtype=torch.float64)
    loss = graph_laplacian_loss(pred, left, curr, curr, patch_size=5, alpha=alpha, backend=backend)
    assert math.isfinite(loss.item()) and loss.item() > 0
    reference = graph_laplacian_reference(pred, left, curr, curr, patch_size=5, alpha=alpha)
    torch.testing.assert_close(loss, reference, rtol=1e-10, atol=0)
    flat = graph_laplacian_loss(torch.full_like(pred, 3.0), left, curr, curr, patch_size=5, alpha=alpha,
                                backend=backend)
    assert flat.item() == 0.0


def test_float16_input_is_computed_in_float32():
    pred, left, curr, fine = (t.half() for t in _scene(1, 20, 20, torch.float32, seed=6))
    half = pred.clone().requires_grad_(True)
    loss = graph_laplacian_loss(half, left, curr, fine, patch_size=10)
    loss.backward()
    assert loss.dtype == torch.float16 and half.grad.dtype == torch.float16
    single = graph_laplacian_loss(pred.float(), left.float(), curr.float(), fine.float(), patch_size=10)
    assert loss.item() == pytest.approx(single.item(), rel=2e-3)


@pytest.mark.parametrize(
    "shapes, match, named",
    [
        (((1, 1, 8, 8), (1, 3, 8, 8), (1, 1, 8, 9), (1, 1, 8, 8)), "same batch and spatial size", (1, 1, 8, 9)),
        (((2, 1, 8, 8), (1, 3, 8, 8), (2, 1, 8, 8), (2, 1, 8, 8)), "same batch and spatial size", (1, 3, 8, 8)),
        (((1, 2, 8, 8), (1, 3, 8, 8), (1, 1, 8, 8), (1, 1, 8, 8)), "pred must have 1 channel", (1, 2, 8, 8)),
        (((1, 1, 8, 8), (1, 2, 8, 8), (1, 1, 8, 8), (1, 1, 8, 8)), "left must be B x 3 x H x W", (1, 2, 8, 8)),
        (((1, 1, 8, 8), (1, 3, 8, 8), (1, 1, 8, 8), (1, 8, 8)), "fine must be B x C x H x W", (1, 8, 8)),
    ],
)
def test_bad_shapes_raise_with_the_shapes(shapes, match, named):
    tensors = [torch.zeros(shape) for shape in shapes]
    with pytest.raises(ValueError, match=match) as error:
        graph_laplacian_loss(*tensors, patch_size=4)
    assert str(named) in str(error.value)


@pytest.mark.parametrize(
    "params, match",
    [
        (dict(patch_size=1), "patch_size"),
        (dict(patch_size=4, min_degree=16), "min_degree"),
        (dict(min_degree=0), "min_degree"),
        (dict(alpha=-0.1), "alpha"),
        (dict(w_fine=float("nan")), "w_fine"),
    ],
)
def test_bad_parameters_raise(params, match):
    with pytest.raises(ValueError, match=match):
        GraphLaplacianLayer(**params)


def test_window_groups_cover_every_patch_with_edges_once(monkeypatch):
    # Limits sorted descending; the last patches' limits are below alpha (no pair can be an edge).
    p, alpha = 6, 0.5
    table = _common.alpha_l2_offsets(p, alpha, torch.float64, "cpu")
    limits = torch.tensor([30.0, 30.0, 9.0, 4.0, 4.0, 1.0, 0.6, 0.4, 0.1], dtype=torch.float64)
    extents = windows.window_extents(limits, table, p)
    # extent at dy = 0: the largest dx with alpha dx^2 <= limit (capped at P - 1).
    assert extents[:, 0].tolist() == [5, 5, 4, 2, 2, 1, 1, 0, 0]
    assert extents[2].tolist() == [4, 4, 3, 3, 1, -1]  # dy^2 + dx^2 <= 18
    for step_cost, expected_groups in ((0, 4), (10 ** 12, 1)):
        monkeypatch.setattr(windows, "WINDOW_STEP_COST", step_cost)
        groups, _ = windows.window_groups(extents, p)
        assert groups[0][0] == 0
        assert groups[-1][1] == 7  # the two patches without any possible edge are skipped
        assert all(a[1] == b[0] for a, b in zip(groups, groups[1:]))  # contiguous, no overlap
        assert len(groups) == expected_groups
        # each group is swept with its first (widest) patch's window
        assert all(extent == extents[start].tolist() for start, _, extent in groups)


@pytest.mark.parametrize("patches, limit, expected", [
    (288, 6.0, "windows"),  # a CPU training crop: per-step overhead dominates
    (6144, 87.0, "offsets"),  # the paper's batch, every patch saturated: slots dominate
])
def test_cost_model_picks_the_sweep_for_the_workload(monkeypatch, patches, limit, expected):
    picked = []
    for module in (offsets, windows):
        monkeypatch.setattr(module, "sweep", lambda *args, name=module.__name__: picked.append(name.split(".")[-1]))
    p = 20
    table = _common.alpha_l2_offsets(p, 0.2, torch.float32, "cpu")
    planes = torch.zeros(4, p, p, patches)
    torch_sweeps.cost_model_sweep(planes, p, table, torch.full((patches,), limit), True)
    assert picked == [expected]


@needs_numba
@pytest.mark.parametrize("chunk_slots, threads", [
    (1, 1),  # one patch per chunk, the buffer sized by the largest patch
    (700, 2),  # chunks of a few patches, two threads
    (1 << 18, 5),  # more threads than the patches of a small batch allow
])
def test_cpu_kernel_chunks_and_threads_match_reference(monkeypatch, chunk_slots, threads):
    monkeypatch.setattr(numba_cpu, "_CHUNK_SLOTS", chunk_slots)
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    pred, left, curr, fine = _scene(2, 26, 31, torch.float64, seed=5)
    for params in (dict(patch_size=6), dict(patch_size=4, min_degree=15)):  # the latter: complete graphs
        loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, backend="numba", **params)
        ref_loss, ref_grad = _loss_and_grad(graph_laplacian_reference, pred, left, curr, fine, **params)
        assert ref_loss > 1.0
        torch.testing.assert_close(loss, ref_loss, rtol=1e-10, atol=0)
        torch.testing.assert_close(grad, ref_grad, rtol=1e-10, atol=1e-10 * ref_grad.abs().max().item())


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("levels", [4, 1000])
def test_cpu_kernel_limits_equal_the_exact_eps2_bit_for_bit(dtype, levels):
    # Exemplars on a coarse grid make many pairs tie at eps^2: the edge set depends on every bit.
    g = torch.Generator().manual_seed(7)
    p, alpha, min_degree = 8, 0.2, 4
    tiles = (torch.randint(0, levels, (3, 40, p * p), generator=g).to(dtype) * (9.0 / levels))
    table = _common.alpha_l2_offsets(p, alpha, dtype, "cpu")
    d2_max = _common.denormal_free_d2(dtype)
    exact = _torch_common.epsilon2(_torch_common.patch_last(tiles, p), tiles, p, table, min_degree).clamp(max=d2_max)
    tables = numba_cpu.typed_tables(p, _common.half_offsets(p), table, min_degree, tiles.numpy().dtype)
    limits = numba_cpu.limits(tiles.numpy(), p, tables, min_degree, d2_max)
    assert torch.equal(torch.from_numpy(limits), exact)
    assert exact.min() > 0 and exact.unique().numel() > 1  # non-trivial limits


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_loss_without_gradient_equals_the_loss_with_it(dtype, backend):
    # Under torch.no_grad() the fast path skips accumulating L s; the loss must not change.
    pred, left, curr, fine = _scene(2, 26, 31, dtype, seed=2)
    loss, _ = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, patch_size=6, backend=backend)
    with torch.no_grad():
        plain = graph_laplacian_loss(pred, left, curr, fine, patch_size=6, backend=backend)
    assert loss > 1.0
    torch.testing.assert_close(plain, loss, rtol=RTOL[dtype], atol=0)


def test_backend_reference_is_graph_laplacian_reference():
    pred, left, curr, fine = _scene(1, 20, 30, torch.float64, seed=8)
    loss, grad = _loss_and_grad(graph_laplacian_loss, pred, left, curr, fine, patch_size=10, backend="reference")
    ref_loss, ref_grad = _loss_and_grad(graph_laplacian_reference, pred, left, curr, fine, patch_size=10)
    assert ref_loss > 1.0
    assert torch.equal(loss, ref_loss) and torch.equal(grad, ref_grad)


def test_torch_backend_is_the_sweep_the_cost_model_picks(monkeypatch):
    # Few patches with small eps: the windowed sweep; 100 saturated patches: the offset sweep.
    picked = []
    for module in (offsets, windows):
        def recording(*args, sweep=module.sweep, name=module.__name__.split(".")[-1], **kwargs):
            picked.append(name)
            return sweep(*args, **kwargs)
        monkeypatch.setattr(module, "sweep", recording)
    g = torch.Generator().manual_seed(4)
    noise = [torch.rand(1, c, 200, 200, generator=g, dtype=torch.float64) * 80 for c in (1, 3, 1, 1)]
    for inputs, expected in ((_scene(1, 40, 60, torch.float64, seed=1), "windows"), (noise, "offsets")):
        picked.clear()
        loss, grad = _loss_and_grad(graph_laplacian_loss, *inputs, backend="torch")
        assert picked == [expected]
        picked.clear()
        same_loss, same_grad = _loss_and_grad(graph_laplacian_loss, *inputs, backend=expected)
        assert torch.equal(loss, same_loss) and torch.equal(grad, same_grad) and loss > 0


def test_auto_is_numba_on_the_cpu_when_importable_else_torch(monkeypatch):
    assert resolve_backend("auto", "cpu") == ("numba" if numba_cpu.available() else "torch")
    assert resolve_backend("auto", "cuda:0") == "torch"
    pred, left, curr, fine = _scene(1, 20, 20, torch.float32, seed=3)
    assert torch.equal(graph_laplacian_loss(pred, left, curr, fine, patch_size=10),
                       graph_laplacian_loss(pred, left, curr, fine, patch_size=10,
                                            backend=resolve_backend("auto", "cpu")))
    with pytest.raises(ValueError, match="CPU only.*cuda"):
        resolve_backend("numba", "cuda")
    monkeypatch.setattr(numba_cpu, "available", lambda: False)
    assert resolve_backend("auto", "cpu") == "torch"
    with pytest.raises(ValueError, match="needs numba"):
        graph_laplacian_loss(pred, left, curr, fine, patch_size=10, backend="numba")


@pytest.mark.parametrize("backend", ["cuda", "Numba", None, ""])
def test_unknown_backend_raises_with_the_names(backend):
    pred, left, curr, fine = _scene(1, 10, 10, torch.float32)
    with pytest.raises(ValueError, match="backend must be one of 'auto', 'reference'") as error:
        graph_laplacian_loss(pred, left, curr, fine, patch_size=5, backend=backend)
    assert all(repr(name) in str(error.value) for name in BACKENDS)
    with pytest.raises(ValueError, match="backend"):
        GraphLaplacianLayer(backend=backend)


def test_layer_holds_and_uses_its_backend():
    layer = GraphLaplacianLayer(patch_size=10, backend="windows")
    assert layer.backend == "windows" and "backend='windows'" in repr(layer)
    pred, left, curr, fine = _scene(1, 20, 40, torch.float32, seed=12)
    windowed = graph_laplacian_loss(pred, left, curr, fine, patch_size=10, backend="windows")
    assert torch.equal(layer(pred, left, curr, fine), windowed)
    assert GraphLaplacianLayer().backend == "auto"


def test_layers_exports_the_three_faces_and_the_reference():
    assert layers.graph_laplacian_loss is graph_laplacian_loss
    assert layers.GraphLaplacianLayer is GraphLaplacianLayer
    assert layers.graph_laplacian_reference is graph_laplacian_reference
