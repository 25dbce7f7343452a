"""Exact rewrites of the exported network for onnxruntime's CPU kernels.

onnxruntime (MLAS) runs a convolution fastest in its blocked NCHWc layout, which it picks only
when the channel counts are multiples of its block (16 with AVX-512, 8 with AVX2), and its
ConvTranspose is a slower GEMM + col2im. DispNetC hits both: every iconv layer reads
``[skip, deconvN, upsampled_flow]`` with one extra flow channel (97, 193, 385, 769, 1025
channels), and ten deconvolutions upsample by 2. Profiled on this machine (width 1.0, 512 x
512, one thread, CPU time), the two rewrites below take the network from 1.02 s to 0.91 s
(PyTorch eager: 1.07 s); ``benchmarks/bench_onnx.py`` measures them.

Both are exact up to float rounding, and by default both keep every weight as the
initializer of its state_dict name: the rearranged weights are computed in the graph (Slice,
Gather, Transpose, Reshape of the initializer), which onnxruntime folds into constants when the
session starts, so ``zole.onnx.weights`` reads the weights back unchanged. With ``fold=True``
the rearranged weights are stored instead, as initializers named ``<key>/subpixel`` and
``<key>/in_<start>_<stop>`` (``folded_name``); the quantiser needs that (it quantises
initializers per output channel, but a computed weight only per tensor, like an activation),
and ``zole.onnx.weights`` inverts them (``unfold_weights``).

``split_thin_concat_inputs``: a Conv on ``Concat(parts)`` whose trailing parts are thinner than
a block while the leading parts fill whole blocks is computed as
``Conv(Concat(leading), W[:, :c]) + Conv(Concat(trailing), W[:, c:])`` (bias on the first).

``pad_inputs_to_blocks`` (the float32 export's): a Conv on more than one block of channels
but not a whole number of them (conv3) reads zero channels up to whole blocks, so that
onnxruntime runs it in NCHWc too.

``align_symmetric_int8_convs`` (the quantiser's, on the layers it quantises): zero output
channels up to 16 and zero input channels up to a multiple of 4, which MLAS's symmetric int8
convolution needs and DispNetC's conv3 (97 inputs), iconv1 (8 outputs) and predict_flow layers
(1 output) lack.

``drop_dead_nodes``: the Concat that a rewritten Conv read stays in the node list with no
reader, and onnxruntime runs such nodes (at width 1.0 and 1024 x 1024, five Concats and 40 ms of
a 3.5 s run); they are removed last.

``subpixel_deconvolutions``: a ConvTranspose of kernel 4, stride 2, pad 1 (every Deconvolution
of the release) is four 2 x 2 convolutions, one per output phase, evaluated as one Conv with
4 Cout outputs on the input padded by 1, whose phases are cropped and interleaved
(DepthToSpace, DCR). With ``w[ci, co, ky, kx]`` the deconvolution weight, output pixel
``(2i + a, 2j + b)`` sums ``x[i - 1 + a + r, j - 1 + b + s] w[ci, co, 3 - a - 2r, 3 - b - 2s]``
over r, s in {0, 1}: phase (a, b) is a 2 x 2 convolution with kernel rows ``(3 - a, 1 - a)`` and
columns ``(3 - b, 1 - b)``, read at row offset a and column offset b of the padded conv's
(H + 1) x (W + 1) output.
"""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import onnx
from onnx import helper, numpy_helper

__all__ = ["NCHWC_BLOCK", "SYMMETRIC_INPUT_ALIGNMENT", "SYMMETRIC_OUTPUT_CHANNELS",
           "align_symmetric_int8_convs", "consumers_of", "drop_dead_nodes", "optimize_for_cpu",
           "pad_inputs_to_blocks", "space_to_depth_stems",
           "space_to_depth_weight", "space_to_depth_weight_inverse", "split_thin_concat_inputs",
           "subpixel_deconvolutions", "subpixel_weight", "subpixel_weight_inverse",
           "unfold_weights"]

# MLAS's NCHWc block is 16 floats with AVX-512 and 8 with AVX2; a multiple of 16 suits both.
NCHWC_BLOCK = 16
_INT64_MAX = np.iinfo(np.int64).max
# Ops that keep the channel count of their first input (for the channel bookkeeping).
_CHANNEL_PRESERVING = ("LeakyRelu", "Relu", "Div", "Mul", "Identity")
# taps[a][r] = 3 - a - 2 r: the deconvolution kernel rows (and columns) of output phase a.
_SUBPIXEL_TAPS = ((3, 1), (2, 0))
SUBPIXEL_SUFFIX = "/subpixel"
SLICE_SUFFIX = "/in_"
SPACE_TO_DEPTH_SUFFIX = "/space_to_depth"
PADDED_SUFFIX = "/padded_"
# MLAS's symmetric int8 convolution (the indirect-buffer kernels of QLinearConv with int8
# weights of zero point 0) takes a Conv only if its input channels are a multiple of 4 and it
# has at least 16 output channels, a multiple of 8 (AVX2, AVX-VNNI) or 4 (AVX-512); every
# other QLinearConv runs as im2col and a u8 x s8 GEMM, twice as slow on these layers
# (docs/int8.md). 16 output channels meet every x86 kernel's rule.
SYMMETRIC_INPUT_ALIGNMENT = 4
SYMMETRIC_OUTPUT_CHANNELS = 16


def subpixel_weight(weight: np.ndarray) -> np.ndarray:
    """Deconvolution weight ci x co x 4 x 4 -> the phase convolution's (4 co) x ci x 2 x 2,
    phase-major (phase 2a + b): ``out[(2a + b) co + o, i, r, s] = w[i, o, 3 - a - 2r,
    3 - b - 2s]``."""
    taps = np.array(_SUBPIXEL_TAPS)
    phases = weight[:, :, taps][:, :, :, :, taps]            # ci, co, a, r, b, s
    c_in, c_out = weight.shape[:2]
    return np.ascontiguousarray(phases.transpose(2, 4, 1, 0, 3, 5)).reshape(
        4 * c_out, c_in, 2, 2)


def subpixel_weight_inverse(phase_weight: np.ndarray) -> np.ndarray:
    """Inverse of ``subpixel_weight``: (4 co) x ci x 2 x 2 -> ci x co x 4 x 4 (each of the 16
    deconvolution taps appears in exactly one phase)."""
    c_out, c_in = phase_weight.shape[0] // 4, phase_weight.shape[1]
    phases = phase_weight.reshape(2, 2, c_out, c_in, 2, 2).transpose(3, 2, 0, 4, 1, 5)
    weight = np.empty((c_in, c_out, 4, 4), dtype=phase_weight.dtype)
    for a, rows in enumerate(_SUBPIXEL_TAPS):
        for r, ky in enumerate(rows):
            for b, cols in enumerate(_SUBPIXEL_TAPS):
                for c, kx in enumerate(cols):
                    weight[:, :, ky, kx] = phases[:, :, a, r, b, c]
    return weight


def _space_to_depth_taps(k: int):
    """(ky, kx, block channel group 2 py + px, qy, qx) of each tap of a k x k kernel (k odd,
    p = (k - 1) / 2): tap (ky, kx) of the stride-2 convolution reads x at 2 Y - p + ky, which
    is block Y + (ky - p - py) / 2 at parity py = (ky - p) mod 2, tap qy of the stride-1
    convolution padded by ceil(p / 2) before."""
    p = (k - 1) // 2
    before = -(-p // 2)
    for ky in range(k):
        py, qy = (ky - p) % 2, (ky - p - (ky - p) % 2) // 2 + before
        for kx in range(k):
            px, qx = (kx - p) % 2, (kx - p - (kx - p) % 2) // 2 + before
            yield ky, kx, 2 * py + px, qy, qx


def space_to_depth_weight(weight: np.ndarray) -> np.ndarray:
    """Weight co x ci x k x k of a stride-2 convolution padded by p = (k - 1) / 2 (k odd) ->
    the co x 4 ci x (p + 1) x (p + 1) weight of the same convolution on SpaceToDepth(x, 2)
    (channel (2 py + px) ci + c holds x[c, 2 i + py, 2 j + px]), stride 1, padded by
    ceil(p / 2) before and floor(p / 2) after (``_space_to_depth_taps``). The taps past k stay
    zero."""
    c_out, c_in, k = weight.shape[0], weight.shape[1], weight.shape[2]
    out = np.zeros((c_out, 4 * c_in, (k + 1) // 2, (k + 1) // 2), dtype=weight.dtype)
    for ky, kx, group, qy, qx in _space_to_depth_taps(k):
        out[:, group * c_in:(group + 1) * c_in, qy, qx] = weight[:, :, ky, kx]
    return out


def space_to_depth_weight_inverse(blocked: np.ndarray) -> np.ndarray:
    """Inverse of ``space_to_depth_weight``: co x 4 ci x (p + 1) x (p + 1) -> co x ci x k x k,
    k = 2 p + 1."""
    c_out, c_in, k = blocked.shape[0], blocked.shape[1] // 4, 2 * blocked.shape[2] - 1
    weight = np.empty((c_out, c_in, k, k), dtype=blocked.dtype)
    for ky, kx, group, qy, qx in _space_to_depth_taps(k):
        weight[:, :, ky, kx] = blocked[:, group * c_in:(group + 1) * c_in, qy, qx]
    return weight


def _cropped(arrays: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """``<name>/padded_<o>_<i>`` (or ``_<o>``, a bias) -> ``<name>``: the tensor without the
    zero channels ``align_symmetric_int8_convs`` appended."""
    found = {}
    for name, array in arrays.items():
        base, _, counts = name.rpartition(PADDED_SUFFIX)
        sizes = counts.split("_")
        if base and all(size.isdigit() for size in sizes) and len(sizes) <= array.ndim:
            found[base] = array[tuple(slice(0, int(size)) for size in sizes)]
    return found


def unfold_weights(arrays: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """The original tensors of ``fold=True`` initializers: ``<key>/subpixel`` (weight or
    tiled bias), ``<key>/space_to_depth`` and the input-channel slices
    ``<key>/in_<start>_<stop>`` (concatenated), and of the int8 export's zero-padded
    ``<name>/padded_<o>_<i>`` (``align_symmetric_int8_convs``)."""
    found: Dict[str, np.ndarray] = _cropped(arrays)
    slices: Dict[str, List] = {}
    for name, array in {**arrays, **found}.items():
        if name.endswith(SPACE_TO_DEPTH_SUFFIX):
            found[name[: -len(SPACE_TO_DEPTH_SUFFIX)]] = space_to_depth_weight_inverse(array)
        elif name.endswith(SUBPIXEL_SUFFIX):
            key = name[: -len(SUBPIXEL_SUFFIX)]
            found[key] = (subpixel_weight_inverse(array) if array.ndim == 4
                          else array[: array.shape[0] // 4])
        elif SLICE_SUFFIX in name:
            key, _, span = name.rpartition(SLICE_SUFFIX)
            start, _, stop = span.partition("_")
            if start.isdigit() and stop.isdigit():
                slices.setdefault(key, []).append((int(start), int(stop), array))
    for key, parts in slices.items():
        parts.sort(key=lambda part: part[0])
        if parts[0][0] == 0 and all(a[1] == b[0] for a, b in zip(parts, parts[1:])):
            found[key] = np.concatenate([part[2] for part in parts], axis=1)
    return found


def consumers_of(model: onnx.ModelProto) -> Dict[str, List[onnx.NodeProto]]:
    """The nodes that read each tensor of the graph, in graph order."""
    found: Dict[str, List[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            found.setdefault(name, []).append(node)
    return found


def _attributes(node: onnx.NodeProto) -> Dict[str, object]:
    return {attr.name: helper.get_attribute_value(attr) for attr in node.attribute}


class _Rewriter:
    """Rebuilds the node list of a graph; ``constant`` and ``node`` append, with names
    prefixed by the node being rewritten."""

    def __init__(self, model: onnx.ModelProto):
        self.graph = model.graph
        self.weights = {tensor.name: numpy_helper.to_array(tensor)
                        for tensor in model.graph.initializer}
        self.producers = {output: node for node in model.graph.node for output in node.output}
        self.consumers = consumers_of(model)
        self.nodes: List[onnx.NodeProto] = []
        self.prefix = ""

    def initializer(self, name: str, value: np.ndarray) -> str:
        """A new initializer, or the one of that name already made (two Convs on one weight,
        as conv1 and conv2 on the two views, share the rearranged weight too)."""
        if name in self.weights:
            if not np.array_equal(self.weights[name], value):
                raise AssertionError(f"initializer {name} made twice with different values")
            return name
        self.weights[name] = value
        self.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def constant(self, name: str, value) -> str:
        output = self.prefix + name
        self.nodes.append(helper.make_node("Constant", [], [output], name=output,
                                           value=numpy_helper.from_array(np.asarray(value))))
        return output

    def node(self, op_type: str, inputs, name: str, outputs=None, **attributes) -> str:
        outputs = list(outputs) if outputs is not None else [self.prefix + name]
        self.nodes.append(helper.make_node(op_type, list(inputs), outputs,
                                           name=self.prefix + name, **attributes))
        return outputs[0]

    def channels(self, tensor: str) -> Optional[int]:
        """Channel count of ``tensor`` from the weights that produce it (None if unknown)."""
        node = self.producers.get(tensor)
        if node is None:
            return None
        weight = self.weights.get(node.input[1]) if len(node.input) > 1 else None
        if node.op_type == "Conv" and weight is not None:
            return int(weight.shape[0])
        if node.op_type == "ConvTranspose" and weight is not None:
            return int(weight.shape[1]) * int(_attributes(node).get("group", 1))
        if node.op_type in _CHANNEL_PRESERVING:
            return self.channels(node.input[0])
        if node.op_type == "Concat" and _attributes(node).get("axis") == 1:
            parts = [self.channels(name) for name in node.input]
            return None if None in parts else sum(parts)
        return None

    def finish(self) -> None:
        del self.graph.node[:]
        self.graph.node.extend(self.nodes)

    def each(self, op_type: str, matches):
        """The (node, weight) of each ``op_type`` node of the graph for which ``matches(node,
        weight)`` holds, its weight the initializer of its second input (None if it has none),
        the rewriter's prefix set to the node's name; every other node is kept as it is."""
        for node in list(self.graph.node):
            weight = self.weights.get(node.input[1]) if node.op_type == op_type else None
            if not matches(node, weight):
                self.nodes.append(node)
                continue
            self.prefix = node.name
            yield node, weight


def _channel_concat(rewriter: _Rewriter, parts: List[str], name: str) -> str:
    """The channel Concat of ``parts``, or the one part itself (a Concat of one input would
    only copy it)."""
    return parts[0] if len(parts) == 1 else rewriter.node("Concat", parts, name, axis=1)


def split_thin_concat_inputs(model: onnx.ModelProto, block: int = NCHWC_BLOCK,
                             fold: bool = False) -> int:
    """Rewrite in place (see the module docstring); returns the number of Convs rewritten."""
    rewriter = _Rewriter(model)
    count = 0
    for node in model.graph.node:
        source = rewriter.producers.get(node.input[0]) if node.op_type == "Conv" else None
        weight = rewriter.weights.get(node.input[1]) if source is not None else None
        if (weight is None or source.op_type != "Concat" or _attributes(source).get("axis") != 1
                or _attributes(node).get("group", 1) != 1 or weight.shape[1] % block == 0):
            rewriter.nodes.append(node)
            continue
        parts = list(source.input)
        sizes = [rewriter.channels(name) for name in parts]
        if None in sizes and sizes.count(None) == 1:  # e.g. corr: the rest of W's channels
            sizes[sizes.index(None)] = int(weight.shape[1]) - sum(s for s in sizes if s)
        keep = len(parts)
        while keep > 0 and sizes[keep - 1] is not None and sizes[keep - 1] < block:
            keep -= 1
        leading = sum(sizes[:keep]) if None not in sizes[:keep] else None
        if keep in (0, len(parts)) or leading is None or leading % block:
            rewriter.nodes.append(node)
            continue
        rewriter.prefix = node.name + "/blocked/"
        attributes = _attributes(node)
        wide = _channel_concat(rewriter, parts[:keep], "wide_input")
        thin = _channel_concat(rewriter, parts[keep:], "thin_input")
        if fold:
            key, total = node.input[1], int(weight.shape[1])
            wide_weight = rewriter.initializer(f"{key}{SLICE_SUFFIX}0_{leading}",
                                               weight[:, :leading])
            thin_weight = rewriter.initializer(f"{key}{SLICE_SUFFIX}{leading}_{total}",
                                               weight[:, leading:])
        else:
            one = rewriter.constant("axis", np.array([1], np.int64))
            cut = rewriter.constant("cut", np.array([leading], np.int64))
            wide_weight = rewriter.node("Slice", [node.input[1], rewriter.constant(
                "zero", np.array([0], np.int64)), cut, one], "wide_weight")
            thin_weight = rewriter.node("Slice", [node.input[1], cut, rewriter.constant(
                "end", np.array([weight.shape[1]], np.int64)), one], "thin_weight")
        wide_out = rewriter.node("Conv", [wide, wide_weight] + list(node.input[2:]), "wide_conv",
                                 **attributes)
        thin_out = rewriter.node("Conv", [thin, thin_weight], "thin_conv", **attributes)
        rewriter.node("Add", [wide_out, thin_out], "sum", outputs=node.output)
        count += 1
    rewriter.finish()
    return count


def _is_release_deconvolution(node: onnx.NodeProto, weight: Optional[np.ndarray]) -> bool:
    attributes = _attributes(node)
    return (node.op_type == "ConvTranspose" and weight is not None and weight.ndim == 4
            and tuple(weight.shape[2:]) == (4, 4)
            and list(attributes.get("strides", [1, 1])) == [2, 2]
            and list(attributes.get("pads", [0, 0, 0, 0])) == [1, 1, 1, 1]
            and attributes.get("group", 1) == 1
            and list(attributes.get("dilations", [1, 1])) == [1, 1]
            and not any(attributes.get("output_padding", [0, 0]))
            and "output_shape" not in attributes
            and attributes.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET"))


def subpixel_deconvolutions(model: onnx.ModelProto, fold: bool = False) -> int:
    """Rewrite in place (see the module docstring); returns the number of ConvTransposes."""
    rewriter = _Rewriter(model)
    count = 0
    for node, weight in rewriter.each("ConvTranspose", _is_release_deconvolution):
        rewriter.prefix += "/subpixel/"
        c_in, c_out = int(weight.shape[0]), int(weight.shape[1])
        bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
        if fold:
            inputs = [node.input[0], rewriter.initializer(node.input[1] + SUBPIXEL_SUFFIX,
                                                          subpixel_weight(weight))]
            if bias is not None:
                inputs.append(rewriter.initializer(bias + SUBPIXEL_SUFFIX,
                                                   np.tile(rewriter.weights[bias], 4)))
        else:  # subpixel_weight as graph ops on the initializer (folded by onnxruntime)
            taps = rewriter.constant("taps", np.array(_SUBPIXEL_TAPS, np.int64))
            rows = rewriter.node("Gather", [node.input[1], taps], "weight_rows", axis=2)
            phases = rewriter.node("Gather", [rows, taps], "weight_phases", axis=4)
            ordered = rewriter.node("Transpose", [phases], "weight_ordered",
                                    perm=[2, 4, 1, 0, 3, 5])
            inputs = [node.input[0], rewriter.node("Reshape", [ordered, rewriter.constant(
                "weight_shape", np.array([4 * c_out, c_in, 2, 2], np.int64))], "weight")]
            if bias is not None:
                inputs.append(rewriter.node("Tile", [bias, rewriter.constant(
                    "repeats", np.array([4], np.int64))], "bias"))
        padded = rewriter.node("Conv", inputs, "conv", kernel_shape=[2, 2], pads=[1, 1, 1, 1])
        axes = rewriter.constant("axes", np.array([1, 2, 3], np.int64))
        crops = []
        for a in (0, 1):
            for b in (0, 1):
                phase = 2 * a + b
                starts = rewriter.constant(f"starts{phase}",
                                           np.array([phase * c_out, a, b], np.int64))
                # phase a reads rows a .. a + H - 1 of the H + 1 rows
                ends = rewriter.constant(f"ends{phase}", np.array(
                    [(phase + 1) * c_out, -1 if a == 0 else _INT64_MAX,
                     -1 if b == 0 else _INT64_MAX], np.int64))
                crops.append(rewriter.node("Slice", [padded, starts, ends, axes],
                                           f"phase{phase}"))
        stacked = rewriter.node("Concat", crops, "phases", axis=1)
        rewriter.node("DepthToSpace", [stacked], "interleave", outputs=node.output,
                      blocksize=2, mode="DCR")
        count += 1
    rewriter.finish()
    return count


def _is_thin_stride2_stem(node: onnx.NodeProto, weight: Optional[np.ndarray]) -> bool:
    attributes = _attributes(node)
    if node.op_type != "Conv" or weight is None or weight.ndim != 4:
        return False
    k = int(weight.shape[2])
    return (weight.shape[1] < NCHWC_BLOCK // 4 and k == weight.shape[3] and k % 2 == 1 and k > 1
            and list(attributes.get("strides", [1, 1])) == [2, 2]
            and list(attributes.get("pads", [0, 0, 0, 0])) == [(k - 1) // 2] * 4
            and attributes.get("group", 1) == 1
            and list(attributes.get("dilations", [1, 1])) == [1, 1]
            and attributes.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET"))


def space_to_depth_stems(model: onnx.ModelProto) -> int:
    """Rewrite in place, with the weights stored (``fold=True`` only): each stride-2 Conv of an
    odd k x k kernel on fewer than 4 input channels (conv1: 7 x 7 on the 3 colour channels) as
    a stride-1 Conv of ``space_to_depth_weight`` on SpaceToDepth(input, 2), 4x the channels,
    a quarter of the pixels. The same sums, the taps past k being zeros. Measured
    (docs/int8.md): onnxruntime's uint8 QLinearConv of a 3-channel 7 x 7 stride-2 stem is slower
    than its float32 Conv, while the 12-channel 4 x 4 stride-1 one runs twice as fast; in
    float32 the rewrite is slower, so only the quantiser's export takes it. SpaceToDepth has
    no uint8 kernel in onnxruntime, so it stays float, before the stem's input is quantised.
    Returns the number of Convs rewritten."""
    rewriter = _Rewriter(model)
    count = 0
    for node, weight in rewriter.each("Conv", _is_thin_stride2_stem):
        rewriter.prefix += SPACE_TO_DEPTH_SUFFIX + "/"
        p = (int(weight.shape[2]) - 1) // 2
        blocked = rewriter.node("SpaceToDepth", [node.input[0]], "input", blocksize=2)
        weight_name = rewriter.initializer(node.input[1] + SPACE_TO_DEPTH_SUFFIX,
                                           space_to_depth_weight(weight))
        rewriter.node("Conv", [blocked, weight_name] + list(node.input[2:]), "conv",
                      outputs=node.output, kernel_shape=[p + 1, p + 1], strides=[1, 1],
                      pads=[-(-p // 2)] * 2 + [p // 2] * 2)
        count += 1
    rewriter.finish()
    return count


def _conv_weight(rewriter: _Rewriter, node: onnx.NodeProto) -> Optional[np.ndarray]:
    """The 4-D initializer weight of a plain (group 1) Conv, None for any other node."""
    if node.op_type != "Conv" or _attributes(node).get("group", 1) != 1 or len(node.input) < 2:
        return None
    weight = rewriter.weights.get(node.input[1])
    return weight if weight is not None and weight.ndim == 4 else None


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def _zero_channels(rewriter: _Rewriter, tensor: str, count: int, name: str) -> str:
    """``tensor`` (N x C x H x W) read through a Pad of ``count`` zero channels after its C."""
    pads = np.zeros(8, np.int64)
    pads[5] = count
    return rewriter.node("Pad", [tensor, rewriter.constant(name + "_pads", pads)], name)


def pad_inputs_to_blocks(model: onnx.ModelProto, block: int = NCHWC_BLOCK) -> int:
    """Rewrite in place (the float32 export, weights as initializers): a plain Conv whose
    input has more than one block of channels but not a whole number of blocks (conv3: the
    correlation's 81 and conv_redir's 16 at width 0.25, 145 at width 1.0), which onnxruntime
    would run outside its NCHWc kernels, reads its input through a Pad of zero channels up to
    whole blocks, its weight through the same Pad of its input channels (folded into a
    constant when the session starts). The same sums. Measured (docs/int8.md): the shipped
    width-0.25 model 3-14% faster across runs, width 1.0 unchanged within the noise. Returns
    the number of Convs rewritten."""
    rewriter = _Rewriter(model)
    count = 0
    for node, weight in rewriter.each("Conv", lambda node, weight: (
            _conv_weight(rewriter, node) is not None
            and weight.shape[1] > block and weight.shape[1] % block != 0)):
        rewriter.prefix += "/blocks/"
        extra = _round_up(int(weight.shape[1]), block) - int(weight.shape[1])
        inputs = list(node.input)
        inputs[0] = _zero_channels(rewriter, node.input[0], extra, "input")
        inputs[1] = _zero_channels(rewriter, node.input[1], extra, "weight")
        rewriter.nodes.append(helper.make_node("Conv", inputs, list(node.output), name=node.name,
                                               **_attributes(node)))
        count += 1
    rewriter.finish()
    return count


def align_symmetric_int8_convs(model: onnx.ModelProto, float_nodes=()) -> Dict[str, str]:
    """Rewrite in place, weights stored (a ``fold=True`` export, before quantisation), so that
    the Convs to be quantised (not named in ``float_nodes``) meet the channel rules of MLAS's
    symmetric int8 convolution (``SYMMETRIC_INPUT_ALIGNMENT``, ``SYMMETRIC_OUTPUT_CHANNELS``),
    with the same outputs (zero weights on zero channels):

    - a Conv with fewer than 16 output channels (iconv1's two halves: 8; the predict_flow
      layers: 1) gets zero filters up to 16, when its output (alone, or summed with the
      other half of a split layer, then perhaps through a LeakyReLU, which keeps 0 at 0)
      reaches only Convs; they get zero input channels for them;
    - a Conv whose input channels are not a multiple of 4 (conv3: the correlation's 81
      channels and conv_redir's 16; the flow's one channel) and which has 16 outputs or more
      reads its input through a Pad of zero channels up to the multiple (int8 after
      ``zole.onnx.quantize.integer_data_movement``: the zero point), with zero weights on them.

    The padded weights and biases are stored as ``<name>/padded_<o>_<i>`` and
    ``<name>/padded_<o>`` (``unfold_weights`` crops them). A padded Conv keeps its output
    tensor, so a calibration of the unpadded graph holds for it (the zero channels lie inside
    every range). Returns the tensors it adds (the Pads' and the crops' outputs), each with
    the tensor it is read from, whose range it has: ``{new tensor: its input}``."""
    rewriter = _Rewriter(model)
    skip, consumers = set(float_nodes), rewriter.consumers
    outputs = {item.name for item in model.graph.output}

    def quantised_conv(node):
        return None if node is None or node.name in skip else _conv_weight(rewriter, node)

    shape = {node.name: list(weight.shape[:2]) for node in model.graph.node
             for weight in [_conv_weight(rewriter, node)] if weight is not None}
    crop: Dict[str, int] = {}  # float Convs that read the padded tensor: its real channels
    for node in model.graph.node:
        weight = quantised_conv(node)
        if weight is None or weight.shape[0] >= SYMMETRIC_OUTPUT_CHANNELS:
            continue
        group, tensor = [node], node.output[0]
        users = consumers.get(tensor, [])
        if len(users) == 1 and users[0].op_type == "Add":
            other = [rewriter.producers.get(name) for name in users[0].input if name != tensor]
            other_weight = quantised_conv(other[0]) if len(other) == 1 else None
            if other_weight is None or other_weight.shape[0] != weight.shape[0]:
                continue
            group, tensor = [node, other[0]], users[0].output[0]
        users = consumers.get(tensor, [])
        if len(users) == 1 and users[0].op_type in ("LeakyRelu", "Relu"):
            tensor = users[0].output[0]
        users = consumers.get(tensor, [])
        if (tensor in outputs or not users
                or any(_conv_weight(rewriter, user) is None or user.input[0] != tensor
                       or list(user.input).count(tensor) != 1 for user in users)):
            continue
        for member in group:
            shape[member.name][0] = max(shape[member.name][0], SYMMETRIC_OUTPUT_CHANNELS)
        for user in users:
            if user.name in skip:
                crop[user.name] = int(weight.shape[0])
            else:
                shape[user.name][1] = max(shape[user.name][1], SYMMETRIC_OUTPUT_CHANNELS)

    new_tensors: Dict[str, str] = {}
    for node in list(model.graph.node):
        weight = _conv_weight(rewriter, node)
        if weight is None:
            rewriter.nodes.append(node)
            continue
        c_out, c_in = shape[node.name]
        rewriter.prefix = node.name + "/aligned/"
        inputs = list(node.input)
        if node.name in crop:  # a float32 Conv reads the real channels only
            inputs[0] = rewriter.node("Slice", [node.input[0]] + [
                rewriter.constant(name, np.array([value], np.int64)) for name, value in
                (("starts", 0), ("ends", crop[node.name]), ("axes", 1))], "crop")
            new_tensors[inputs[0]] = node.input[0]
        if (node.name not in skip and c_in % SYMMETRIC_INPUT_ALIGNMENT
                and c_out >= SYMMETRIC_OUTPUT_CHANNELS):
            c_in = _round_up(c_in, SYMMETRIC_INPUT_ALIGNMENT)
            inputs[0] = _zero_channels(rewriter, node.input[0], c_in - shape[node.name][1],
                                       "input")
            new_tensors[inputs[0]] = node.input[0]
        if (c_out, c_in) == tuple(weight.shape[:2]) and inputs == list(node.input):
            rewriter.nodes.append(node)
            continue
        if (c_out, c_in) != tuple(weight.shape[:2]):
            padded = np.zeros((c_out, c_in) + weight.shape[2:], weight.dtype)
            padded[: weight.shape[0], : weight.shape[1]] = weight
            inputs[1] = rewriter.initializer(
                f"{node.input[1]}{PADDED_SUFFIX}{weight.shape[0]}_{weight.shape[1]}", padded)
        if len(inputs) > 2 and inputs[2] and c_out != weight.shape[0]:
            bias = rewriter.weights[inputs[2]]
            inputs[2] = rewriter.initializer(f"{inputs[2]}{PADDED_SUFFIX}{bias.shape[0]}",
                                             np.concatenate([bias, np.zeros(
                                                 c_out - bias.shape[0], bias.dtype)]))
        rewriter.nodes.append(helper.make_node("Conv", inputs, list(node.output), name=node.name,
                                               **_attributes(node)))
    rewriter.finish()
    _drop_unused_initializers(model)
    return new_tensors


def drop_dead_nodes(model: onnx.ModelProto) -> int:
    """Remove, in place, the nodes that no graph output depends on (the Concat that a
    rewritten Conv read: onnxruntime would still run it). Returns how many it removed."""
    needed = {output.name for output in model.graph.output}
    kept = []
    for node in reversed(model.graph.node):
        if any(name in needed for name in node.output):
            kept.append(node)
            needed.update(name for name in node.input if name)
    removed = len(model.graph.node) - len(kept)
    del model.graph.node[:]
    model.graph.node.extend(reversed(kept))
    return removed


def _drop_unused_initializers(model: onnx.ModelProto) -> None:
    used = {name for node in model.graph.node for name in node.input}
    kept = [tensor for tensor in model.graph.initializer if tensor.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)


def optimize_for_cpu(model: onnx.ModelProto, fold: bool = False) -> Dict[str, int]:
    """Both rewrites, in place (the channel split first: it reads the ConvTranspose weights
    that give the flow's single channel), then ``drop_dead_nodes``. ``fold``: store the
    rearranged weights (and drop the originals) instead of computing them in the graph, and
    ``space_to_depth_stems`` (the quantiser's export: it pays in int8 only); without it,
    ``pad_inputs_to_blocks`` (the float32 export: the quantiser pads for its own kernels).
    Returns how many nodes each step rewrote or removed."""
    counts = {"split_thin_concat_inputs": split_thin_concat_inputs(model, fold=fold),
              "subpixel_deconvolutions": subpixel_deconvolutions(model, fold=fold)}
    if fold:
        counts["space_to_depth_stems"] = space_to_depth_stems(model)
    else:  # the quantiser aligns its Convs for its own kernels (align_symmetric_int8_convs)
        counts["pad_inputs_to_blocks"] = pad_inputs_to_blocks(model)
    counts["drop_dead_nodes"] = drop_dead_nodes(model)
    if fold:
        _drop_unused_initializers(model)
    return counts
