"""Where the int8 speed-up is lost: every convolution of DispNetC alone, int8 against float32
(not a test; issue 16).

For each ``nn.Conv2d`` of the model, at the shape it runs at in a ``--size`` pair, two
one-node onnxruntime graphs: ``Conv`` (float32) and ``QLinearConv`` (uint8 activations, int8
per-channel weights, as ``zole.onnx.quantize``'s recipe makes it), 1 thread, CPU time, medians
of ``--repeats`` interleaved calls. Beside each layer, a ``MatMul`` / ``QLinearMatMul`` of the
same im2col GEMM shape (M = batch x output pixels, K = in_channels x k x k, N = out_channels;
``bench_onnx.gemm_sessions``) gives what the GEMM alone achieves at that shape. The table says,
per layer, whether int8's loss lies in the GEMM's shape (a small GEMM's fixed costs) or around
it (im2col, requantisation, layout). A layer alone is not the layer inside the deploy graph:
docs/int8.md measures a case where the two disagree.

    .venv/bin/python benchmarks/bench_int8_layers.py [--size 768] [--checkpoint CKPT]
                                                     [--repeats 5]
"""
from __future__ import annotations

import argparse
from typing import Dict

import numpy as np
import onnxruntime
import torch
from onnx import TensorProto, helper, numpy_helper

from bench_onnx import cpu_description, gemm_sessions, interleaved, one_node_session
from zole.checkpoint import load_checkpoint
from zole.models import DispNetC


def conv_shapes(model: DispNetC, size: int):
    """(name, module, input shape, output shape), both N C H W, of every Conv2d in one forward
    of a size x size pair, in the order they run."""
    seen = []
    names = {module: name for name, module in model.named_modules()}
    hooks = [module.register_forward_hook(
        lambda module, inputs, output: seen.append(
            (names[module], module, tuple(inputs[0].shape), tuple(output.shape))))
        for module in model.modules() if isinstance(module, torch.nn.Conv2d)]
    try:
        image = torch.zeros(1, 3, size, size)
        with torch.no_grad():
            model.eval()(image, image)
    finally:
        for hook in hooks:
            hook.remove()
    return seen


def _quantisation_parameters(out_channels: int):
    """QLinearConv's scales and zero points: uint8 activations (zero 128), int8 symmetric
    per-channel weights."""
    return [numpy_helper.from_array(np.array(0.02, np.float32), "xs"),
            numpy_helper.from_array(np.array(128, np.uint8), "xz"),
            numpy_helper.from_array(np.full(out_channels, 0.003, np.float32), "ws"),
            numpy_helper.from_array(np.zeros(out_channels, np.int8), "wz"),
            numpy_helper.from_array(np.array(0.05, np.float32), "ys"),
            numpy_helper.from_array(np.array(128, np.uint8), "yz")]


def conv_sessions(module: torch.nn.Conv2d, shape, rng):
    """float32 Conv and int8 QLinearConv graphs of ``module`` at input ``shape``, and their
    inputs."""
    out_channels, in_channels, kh, kw = module.weight.shape
    attributes = dict(kernel_shape=[kh, kw], strides=list(module.stride),
                      pads=[module.padding[0], module.padding[1]] * 2,
                      dilations=list(module.dilation), group=module.groups)
    x_info = lambda dtype: helper.make_tensor_value_info("x", dtype, list(shape))  # noqa: E731
    y_info = lambda dtype: helper.make_tensor_value_info("y", dtype, None)  # noqa: E731
    weight = rng.standard_normal((out_channels, in_channels, kh, kw)).astype(np.float32)
    bias = rng.standard_normal(out_channels).astype(np.float32)
    float_graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "w", "b"], ["y"], **attributes)], "conv",
        [x_info(TensorProto.FLOAT)], [y_info(TensorProto.FLOAT)],
        [numpy_helper.from_array(weight, "w"), numpy_helper.from_array(bias, "b")])
    int8_graph = helper.make_graph(
        [helper.make_node("QLinearConv", ["x", "xs", "xz", "w", "ws", "wz", "ys", "yz", "b"],
                          ["y"], **attributes)], "qconv",
        [x_info(TensorProto.UINT8)], [y_info(TensorProto.UINT8)],
        [numpy_helper.from_array(rng.integers(-127, 128, weight.shape, dtype=np.int8), "w"),
         numpy_helper.from_array(rng.integers(-1000, 1000, out_channels, dtype=np.int32), "b")]
        + _quantisation_parameters(out_channels))
    x_float = rng.standard_normal(shape).astype(np.float32)
    x_int8 = rng.integers(0, 256, shape, dtype=np.uint8)
    return ((one_node_session(float_graph), {"x": x_float}),
            (one_node_session(int8_graph), {"x": x_int8}))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=768, help="the pair's side in pixels")
    parser.add_argument("--checkpoint", help="the model whose layer shapes are measured "
                                             "(default: the shipped one)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    model = load_checkpoint(args.checkpoint)
    print(f"CPU: {cpu_description()}")
    print(f"onnxruntime {onnxruntime.__version__}; {model.arch} width {model.width:g}, "
          f"{args.size}² pair; 1 thread, CPU time, medians of {args.repeats} interleaved calls")
    print()
    print("| layer | input N x C x H x W | k/s | GEMM M x K x N | float32 Conv ms | int8 QLinearConv ms | "
          "Conv ratio | GEMM alone ratio | float32 GFLOP/s | int8 GOP/s |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|---:|")
    totals: Dict[str, float] = {"float": 0.0, "int8": 0.0, "gemm_float": 0.0, "gemm_int8": 0.0}
    for name, module, shape, out in conv_shapes(model, args.size):
        (float_session, float_feed), (int8_session, int8_feed) = conv_sessions(module, shape, rng)
        _, cpu = interleaved({"float": lambda: float_session.run(None, float_feed),
                              "int8": lambda: int8_session.run(None, int8_feed)}, args.repeats)
        m = out[0] * out[2] * out[3]
        k = module.in_channels * module.kernel_size[0] * module.kernel_size[1]
        n = module.out_channels
        (gf, gf_feed), (gi, gi_feed) = gemm_sessions(m, k, n, rng)
        _, gemm = interleaved({"float": lambda: gf.run(None, gf_feed),
                               "int8": lambda: gi.run(None, gi_feed)}, args.repeats)
        flops = 2.0 * m * k * n
        for key, value in (("float", cpu["float"]), ("int8", cpu["int8"]),
                           ("gemm_float", gemm["float"]), ("gemm_int8", gemm["int8"])):
            totals[key] += value
        print(f"| {name} | {'x'.join(map(str, shape))} | {module.kernel_size[0]}/"
              f"{module.stride[0]} | {m}x{k}x{n} | {1e3 * cpu['float']:.2f} | "
              f"{1e3 * cpu['int8']:.2f} | {cpu['float'] / cpu['int8']:.2f}x | "
              f"{gemm['float'] / gemm['int8']:.2f}x | {flops / cpu['float'] / 1e9:.0f} | "
              f"{flops / cpu['int8'] / 1e9:.0f} |")
    print(f"| all | | | | {1e3 * totals['float']:.1f} | {1e3 * totals['int8']:.1f} | "
          f"{totals['float'] / totals['int8']:.2f}x | "
          f"{totals['gemm_float'] / totals['gemm_int8']:.2f}x | | |")


if __name__ == "__main__":
    main()
