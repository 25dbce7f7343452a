"""zole.onnx.correlation: the shape-generic Correlation1D of the export, against the naive
reference, in PyTorch and as ONNX run by onnxruntime at widths it was not traced at."""
import io

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from layers import Correlation1D, correlation1d_reference
from zole.models import build_model
from zole.onnx.correlation import ExportCorrelation1D, exportable_correlation


@pytest.mark.parametrize("pad, max_displacement, stride_2", [
    (40, 40, 1),   # DispNetC's corr
    (4, 4, 2),     # subsampled displacements
    (6, 4, 1),     # pad > max_displacement: wider output
    (2, 4, 1),     # pad < max_displacement: narrower output
    (0, 0, 1),     # zero shift only
])
def test_matches_the_reference(pad, max_displacement, stride_2):
    torch.manual_seed(0)
    left, right = torch.randn(2, 5, 3, 23), torch.randn(2, 5, 3, 23)
    expected = correlation1d_reference(left, right, pad, 1, max_displacement, 1, stride_2)
    got = ExportCorrelation1D(pad, max_displacement, stride_2)(left, right)
    assert got.shape == expected.shape
    assert expected.abs().max() > 0.1
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_refuses_what_it_does_not_implement():
    with pytest.raises(ValueError, match="kernel_size 1 and stride_1 1.*kernel_size=3"):
        ExportCorrelation1D.from_layer(Correlation1D(4, 3, 4, 1, 1))
    with pytest.raises(ValueError, match="stride_2 >= 1"):
        ExportCorrelation1D(4, 4, 0)
    with pytest.raises(ValueError, match=r"\(1, 4, 2, 9\) and \(1, 4, 2, 8\)"):
        ExportCorrelation1D(4, 4)(torch.zeros(1, 4, 2, 9), torch.zeros(1, 4, 2, 8))


# the input check's comparison becomes a trace constant; the exporter's constant-folding notice
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore:Constant folding")
def test_onnx_graph_runs_at_other_sizes_with_few_large_ops():
    layer = ExportCorrelation1D(40, 40)
    buffer = io.BytesIO()
    torch.onnx.export(layer, (torch.zeros(1, 8, 6, 48), torch.zeros(1, 8, 6, 48)), buffer,
                      dynamo=False, opset_version=18, input_names=["left", "right"],
                      output_names=["corr"],
                      dynamic_axes={name: {0: "N", 2: "H", 3: "W"}
                                    for name in ("left", "right", "corr")})
    graph = onnx.load_from_string(buffer.getvalue()).graph
    ops = [node.op_type for node in graph.node]
    # One product for all 81 displacements, no per-displacement Slice / Mul / Reduce chains.
    assert ops.count("MatMul") == 1
    assert ops.count("Slice") <= 3 and "ReduceSum" not in ops and ops.count("Mul") <= 4
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    torch.manual_seed(1)
    for shape in ((1, 8, 6, 48), (2, 8, 5, 70), (1, 8, 3, 17)):
        left, right = torch.randn(shape), torch.randn(shape)
        got = session.run(None, {"left": left.numpy(), "right": right.numpy()})[0]
        np.testing.assert_allclose(got, correlation1d_reference(left, right).numpy(),
                                   rtol=1e-5, atol=1e-6)


def test_swapped_in_only_for_the_block():
    model = build_model("DispNetC", width=0.125)
    original = model.corr
    with exportable_correlation(model) as exporting:
        assert isinstance(exporting.corr, ExportCorrelation1D)
        assert exporting.corr.pad == 40 and exporting.corr.max_displacement == 40
    assert model.corr is original
    dispnets = build_model("DispNetS", width=0.125)
    with exportable_correlation(dispnets) as exporting:
        assert exporting is dispnets and not hasattr(dispnets, "corr")
