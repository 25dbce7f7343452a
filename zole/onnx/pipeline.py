"""The deploy pipeline of ``zole.inference.predict`` as ONNX nodes around the exported network.

``deploy_model(raw, mean)`` takes the bare network graph (inputs ``img0``/``img1``, output
``predict_flow1``, from ``zole.onnx.export``) and wraps it, in the graph, into what the Caffe
deploy net and ``zole.inference._deploy`` compute (blob names of the new nodes in brackets)::

    left, right          uint8 N x H x W x 3 (BGR, NHWC: what cv2.imread gives)
    Transpose            uint8 N x 3 x H x W                            [deploy/left_nchw]
    Cast, Mul 1/255      float N x 3 x H x W
    Sub mean             x 1/255 - mean: left mean[0] (Eltwise coeff 1/255, img0s_aug blob 2),
                         right mean[1] (img1s_aug blob 2)
    adapted (aH, aW)     ceil(H / 64) 64, ceil(W / 64) 64 from Shape   [deploy/adapted_size]
    Resize               -> img0, img1: N x 3 x aH x aW                 (the network's inputs)
    network              -> predict_flow1: N x 1 x aH/2 x aW/2, negative disparity
    Resize               -> N x 1 x H x W
    Mul -(W / aW)        scale to input pixels and flip Caffe's sign
    Squeeze axis 1       -> disparity: float32 N x H x W

Every Resize is ``mode linear, coordinate_transformation_mode half_pixel, antialias 1,
exclude_outside 1`` (opset 18): this is PyTorch's ``F.interpolate(bilinear, align_corners=False,
antialias=shrinking)`` of ``zole.inference.resample``: ONNX's antialias only acts on an axis
that shrinks (the triangle of width in/out there, plain bilinear on an axis that grows), and
``exclude_outside`` drops and renormalises the taps beyond the border as PyTorch does. The
input resize only ever enlarges; the output resize shrinks for images under 32 px.

The layout changes on the uint8 image, a quarter of the bytes of the float one, and the mean
(1 x 3 x 1 x 1 per view) is then subtracted over each channel's contiguous H x W run: the same
values as the earlier order (Cast, Mul, Sub of a mean row in NHWC, then the Transpose), with
2.15 against 2.52 ms per 768 x 768 view and 4.57 against 6.69 ms per 1024 x 1024 one
(onnxruntime, 1 thread, docs/int8.md).
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from zole.models.dispnet import INPUT_MULTIPLE, INPUT_SCALE
from zole.onnx_runtime import DEPLOY_INPUTS, DEPLOY_OUTPUT, RAW_INPUTS, RAW_OUTPUT

__all__ = ["RESIZE_OPSET", "RESIZE_ATTRIBUTES", "MEAN_INITIALIZER", "DEPLOY_NODE_PREFIX",
           "deploy_model"]

# Resize's antialias attribute appeared in opset 18.
RESIZE_OPSET = 18
RESIZE_ATTRIBUTES = {"mode": "linear", "coordinate_transformation_mode": "half_pixel",
                     "antialias": 1, "exclude_outside": 1}
# The state_dict key of the per-channel means (2 x 3 x 1 x 1: left, right), kept as the
# initializer's name.
MEAN_INITIALIZER = "mean"
DEPLOY_NODE_PREFIX = "deploy/"


class _Nodes:
    """Accumulates the new nodes. Node names, and the names of the tensors they make, get the
    ``deploy/`` prefix; only img0, img1 and disparity keep theirs (the network's inputs and the
    model's output)."""

    def __init__(self):
        self.nodes = []

    def add(self, op_type: str, inputs, output: str, **attributes) -> str:
        tensor = output if output in RAW_INPUTS + (DEPLOY_OUTPUT,) else DEPLOY_NODE_PREFIX + output
        self.nodes.append(helper.make_node(op_type, list(inputs), [tensor],
                                           name=DEPLOY_NODE_PREFIX + output, **attributes))
        return tensor

    def constant(self, output: str, value: np.ndarray) -> str:
        return self.add("Constant", [], output, value=numpy_helper.from_array(value))


def _ints(*values: int) -> np.ndarray:
    return np.array(values, dtype=np.int64)


def _deploy_nodes(pre: _Nodes, post: _Nodes) -> None:
    """Preprocessing into ``pre`` (its last nodes produce img0, img1), postprocessing of
    predict_flow1 into ``post``."""
    zero, one = pre.constant("zero", _ints(0)), pre.constant("one", _ints(1))
    two, three = pre.constant("two", _ints(2)), pre.constant("three", _ints(3))
    shape = pre.add("Shape", [DEPLOY_INPUTS[0]], "input_shape")            # N, H, W, 3
    batch = pre.add("Slice", [shape, zero, one], "batch")
    size = pre.add("Slice", [shape, one, three], "size")                   # H, W
    multiple = pre.constant("input_multiple", _ints(INPUT_MULTIPLE))
    # ceil(x / 64) 64 = floor((x + 63) / 64) 64 (int64 Div truncates; x > 0)
    rounded_up = pre.add("Add", [size, pre.constant("multiple_minus_one",
                                                    _ints(INPUT_MULTIPLE - 1))], "size_up")
    adapted = pre.add("Mul", [pre.add("Div", [rounded_up, multiple], "blocks"), multiple],
                      "adapted_size")                                      # aH, aW
    net_size = pre.add("Concat", [batch, three, adapted], "network_input_size", axis=0)
    out_size = pre.add("Concat", [batch, one, size], "output_size", axis=0)

    scale = pre.constant("input_scale", np.array(INPUT_SCALE, dtype=np.float32))
    rows = (zero, one, two)
    for row, (view, blob) in enumerate(zip(DEPLOY_INPUTS, RAW_INPUTS)):
        view_mean = pre.add("Slice", [MEAN_INITIALIZER, rows[row], rows[row + 1]],
                            f"{view}_mean")                                # 1 x 3 x 1 x 1
        image = pre.add("Transpose", [view], f"{view}_nchw", perm=[0, 3, 1, 2])  # uint8
        image = pre.add("Cast", [image], f"{view}_float", to=TensorProto.FLOAT)
        image = pre.add("Mul", [image, scale], f"{view}_scaled")
        image = pre.add("Sub", [image, view_mean], f"{view}_nomean")
        pre.add("Resize", [image, "", "", net_size], blob, **RESIZE_ATTRIBUTES)

    flow = post.add("Resize", [RAW_OUTPUT, "", "", out_size], "flow_resized",
                    **RESIZE_ATTRIBUTES)
    # Eltwise coeff W / aW (disparity in input pixels), then the sign flip of Caffe's writer.
    width = post.add("Cast", [post.add("Slice", [size, one, two], "width")], "width_float",
                     to=TensorProto.FLOAT)
    adapted_width = post.add("Cast", [post.add("Slice", [adapted, one, two], "adapted_width")],
                             "adapted_width_float", to=TensorProto.FLOAT)
    factor = post.add("Neg", [post.add("Div", [width, adapted_width], "width_ratio")],
                      "disparity_factor")
    post.add("Squeeze", [post.add("Mul", [flow, factor], "flow_scaled"), one], DEPLOY_OUTPUT)


def deploy_model(raw: onnx.ModelProto, mean: np.ndarray,
                 size: Optional[Tuple[int, int]] = None) -> onnx.ModelProto:
    """The deploy model: ``raw`` (not modified) wrapped in the nodes of the module docstring.

    ``mean``: the 2 x 3 x 1 x 1 per-channel means (BGR, 0..1) of the left and the right image
    (a model's ``mean`` buffer), stored as initializer ``mean``.
    ``size``: (H, W) of a static-shape export (batch 1), None for dynamic N, H, W.
    """
    opset = next((entry.version for entry in raw.opset_import if entry.domain in ("", "ai.onnx")),
                 None)
    if opset is None or opset < RESIZE_OPSET:
        raise ValueError(f"the deploy pipeline needs opset >= {RESIZE_OPSET} (Resize antialias), "
                         f"the network was exported with opset {opset}; use --raw for older "
                         "runtimes")
    names = [item.name for item in raw.graph.input]
    outputs = [item.name for item in raw.graph.output]
    if sorted(names) != sorted(RAW_INPUTS) or outputs != [RAW_OUTPUT]:
        raise ValueError(f"deploy_model expects the bare network (inputs {RAW_INPUTS}, output "
                         f"{RAW_OUTPUT}), got inputs {names} and outputs {outputs}")
    mean = np.asarray(mean, dtype=np.float32)
    if mean.shape != (len(DEPLOY_INPUTS), 3, 1, 1):
        raise ValueError(f"mean must be 2 x 3 x 1 x 1 (left, right), got {mean.shape}")

    model = onnx.ModelProto()
    model.CopyFrom(raw)
    graph = model.graph
    pre, post = _Nodes(), _Nodes()
    _deploy_nodes(pre, post)
    network = list(graph.node)
    del graph.node[:]
    graph.node.extend(pre.nodes + network + post.nodes)  # topological order
    graph.initializer.append(numpy_helper.from_array(mean, MEAN_INITIALIZER))

    batch, height, width = ("N", "H", "W") if size is None else (1, int(size[0]), int(size[1]))
    del graph.input[:]
    graph.input.extend(helper.make_tensor_value_info(view, TensorProto.UINT8,
                                                     [batch, height, width, 3])
                       for view in DEPLOY_INPUTS)
    del graph.output[:]
    graph.output.extend([helper.make_tensor_value_info(DEPLOY_OUTPUT, TensorProto.FLOAT,
                                                       [batch, height, width])])
    # predict_flow1 is now an inner tensor; drop stale shape annotations of the old inputs.
    kept = [info for info in graph.value_info if info.name not in RAW_INPUTS]
    del graph.value_info[:]
    graph.value_info.extend(kept)
    return model
