"""DispNetC forward speed on this machine's CPU against its own matmul rate (not a test).

For each input size: the eval, no_grad forward of DispNetC at width 1.0 (median of repeats),
its achieved GFLOP/s from an analytic FLOP count of the layer table (2 x multiply-adds of every
convolution and deconvolution, plus the correlation's 2 x 81 x C per conv2 pixel), the compute
bound (median rate of a large float32 torch.matmul), and the share of the forward spent in
Correlation1D (the corr call alone, timed on conv2-sized features). Variants (NCHW instead of
the default NHWC activations, oneDNN off, one thread) are timed in the same run, interleaved
round by round with the default and the matmul, so only ratios within one run are compared:
the machine is shared and absolute numbers are noisy.

    .venv/bin/python benchmarks/bench_model.py [--sizes 768 1024] [--repeats 3] [--variants]
                                               [--layers]
"""
from __future__ import annotations

import argparse
import statistics
import time
from contextlib import contextmanager
from typing import Callable, Dict, Tuple

import torch

from zole.models import DispNetC
from zole.models.dispnet import CONVOLUTION, CorrelationSpec, LayerSpec

MATMUL_SIZE = 2048


def layer_flops(model: DispNetC, height: int, width: int) -> Dict[str, float]:
    """FLOPs (2 x multiply-adds) per Caffe layer of ``model`` for one H x W pair, from the
    layer table and the instantiated channel counts."""
    sizes: Dict[str, Tuple[int, int]] = {"img0": (height, width), "img1": (height, width)}
    flops = {}
    for entry in model.LAYER_TABLE:
        if isinstance(entry, CorrelationSpec):
            h, w = sizes[entry.bottoms[0]]
            channels = model.conv2.out_channels
            flops[entry.name] = 2.0 * h * w * entry.num_output * channels
            sizes[entry.top] = (h, w)
            continue
        spec: LayerSpec = entry
        module = getattr(model, spec.name)
        h, w = sizes[spec.bottoms[0][0]]
        k, s, p = spec.kernel_size, spec.stride, spec.pad
        if spec.type == CONVOLUTION:
            out = ((h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1)
            macs = out[0] * out[1] * module.out_channels * module.in_channels * k * k
        else:  # every input pixel scatters a k x k x out_channels patch
            out = ((h - 1) * s - 2 * p + k, (w - 1) * s - 2 * p + k)
            macs = h * w * module.in_channels * module.out_channels * k * k
        flops[spec.name] = 2.0 * macs * len(spec.bottoms)
        for top in spec.tops:
            sizes[top] = out
    return flops


@contextmanager
def variant(name: str, model: DispNetC):
    """Run the body under one configuration: "default" (NHWC activations on CPU, oneDNN, all
    threads), "NCHW", "oneDNN off" or "1 thread"."""
    threads, mkldnn = torch.get_num_threads(), torch.backends.mkldnn.enabled
    if name == "NCHW":
        model.channels_last_on_cpu = False
    elif name == "oneDNN off":
        torch.backends.mkldnn.enabled = False
    elif name == "1 thread":
        torch.set_num_threads(1)
    elif name != "default":
        raise ValueError(f"unknown variant {name!r}")
    try:
        yield
    finally:
        model.channels_last_on_cpu = type(model).channels_last_on_cpu
        torch.backends.mkldnn.enabled = mkldnn
        torch.set_num_threads(threads)


def interleaved(functions: Dict[str, Callable[[], object]], repeats: int) -> Dict[str, float]:
    """Median seconds of each function, calls interleaved round by round so that all of them
    see the same load of the shared machine."""
    for function in functions.values():
        function()  # warm-up: oneDNN primitive creation, allocator
    times = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def forward_function(model: DispNetC, size: int, configuration: str) -> Callable[[], object]:
    img0 = torch.randn(1, 3, size, size)
    img1 = torch.randn(1, 3, size, size)

    def run():
        with variant(configuration, model), torch.no_grad():
            return model(img0, img1)
    return run


def correlation_function(model: DispNetC, size: int) -> Callable[[], object]:
    channels = model.conv2.out_channels
    # conv2a / conv2b as the model hands them to corr (NHWC on CPU)
    left, right = (torch.randn(1, channels, size // 4, size // 4).contiguous(
        memory_format=torch.channels_last) for _ in range(2))

    def run():
        with torch.no_grad():
            return model.corr(left, right)
    return run


def matmul_function() -> Callable[[], object]:
    a = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    b = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    return lambda: torch.matmul(a, b)


def layer_table(model: DispNetC, size: int, flops: Dict[str, float]) -> None:
    """Per-layer time (forward hooks, one forward after a warm-up) and GFLOP/s."""
    seconds: Dict[str, float] = {}
    handles = []
    for name, module in [(n, m) for n, _, m in model.caffe_layers()] + [("corr", model.corr)]:
        def before(module, inputs, name=name):
            seconds[name] = -time.perf_counter()

        def after(module, inputs, output, name=name):
            seconds[name] += time.perf_counter()
        handles += [module.register_forward_pre_hook(before), module.register_forward_hook(after)]
    run = forward_function(model, size, "default")
    run()
    run()
    for handle in handles:
        handle.remove()
    print(f"  per layer at {size}x{size} (one forward):")
    for name, value in sorted(seconds.items(), key=lambda item: -item[1]):
        print(f"    {name:18s} {value * 1000:8.1f} ms {flops[name] / value / 1e9:7.1f} GFLOP/s "
              f"{flops[name] / 1e9:7.2f} GFLOP")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", action="store_true",
                        help="also time NCHW activations, oneDNN off and 1 thread")
    parser.add_argument("--layers", action="store_true", help="print a per-layer breakdown")
    args = parser.parse_args()

    torch.manual_seed(0)
    model = DispNetC(1.0).eval()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"oneDNN {'on' if torch.backends.mkldnn.enabled else 'off'}; medians of "
          f"{args.repeats}, all timings of one size interleaved")
    for size in args.sizes:
        flops = layer_flops(model, size, size)
        total = sum(flops.values())
        functions = {"default": forward_function(model, size, "default"),
                     "corr": correlation_function(model, size),
                     "matmul": matmul_function()}
        if args.variants:
            for name in ("NCHW", "oneDNN off", "1 thread"):
                functions[name] = forward_function(model, size, name)
        seconds = interleaved(functions, args.repeats)
        forward, bound = seconds["default"], 2.0 * MATMUL_SIZE ** 3 / seconds["matmul"] / 1e9
        rate = total / forward / 1e9
        print(f"\n1x3x{size}x{size}: {total / 1e9:.1f} GFLOP, forward {forward:.3f} s = "
              f"{rate:.1f} GFLOP/s = {100 * rate / bound:.0f}% of the compute bound "
              f"({MATMUL_SIZE}x{MATMUL_SIZE} float32 matmul: {bound:.1f} GFLOP/s)")
        print(f"  Correlation1D alone {seconds['corr'] * 1000:.1f} ms = "
              f"{100 * seconds['corr'] / forward:.1f}% of the forward "
              f"({100 * flops['corr'] / total:.2f}% of the FLOPs)")
        for name in ("NCHW", "oneDNN off", "1 thread"):
            if name in seconds:
                print(f"  {name}: {seconds[name] / forward:.2f} x the default time")
        if args.layers:
            layer_table(model, size, flops)


if __name__ == "__main__":
    main()
