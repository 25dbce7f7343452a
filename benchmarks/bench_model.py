"""DispNetC forward speed on this machine's CPU against its own matmul rate (not a test).

For each input size: the eval, no_grad forward of DispNetC at width 1.0 (median of repeats),
its achieved GFLOP/s from an analytic FLOP count of the layer table (2 x multiply-adds of every
convolution and deconvolution, plus the correlation's 2 x 81 x C per conv2 pixel), the compute
bound (median rate of a large float32 torch.matmul), and the share of the forward spent in
Correlation1D (the corr call alone, timed on conv2-sized features). Variants (channels_last,
oneDNN off, threads) are measured in the same run, so only ratios within one run are compared:
the machine is shared and absolute numbers are noisy.

    .venv/bin/python benchmarks/bench_model.py [--sizes 768 1024] [--repeats 3] [--variants]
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


def median_seconds(function: Callable[[], object], repeats: int) -> float:
    function()  # warm-up: oneDNN primitive creation, allocator
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def matmul_gflops(repeats: int) -> float:
    """Compute bound: median rate of an n x n float32 matmul (2 n^3 FLOPs)."""
    a = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    b = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    seconds = median_seconds(lambda: torch.matmul(a, b), repeats)
    return 2.0 * MATMUL_SIZE ** 3 / seconds / 1e9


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
def mkldnn_enabled(enabled: bool):
    previous = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = previous


def time_forward(model: DispNetC, size: int, repeats: int, channels_last: bool = False) -> float:
    img0 = torch.randn(1, 3, size, size)
    img1 = torch.randn(1, 3, size, size)
    if channels_last:
        img0 = img0.contiguous(memory_format=torch.channels_last)
        img1 = img1.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        return median_seconds(lambda: model(img0, img1), repeats)


def time_correlation(model: DispNetC, size: int, repeats: int) -> float:
    channels = model.conv2.out_channels
    left = torch.randn(1, channels, size // 4, size // 4)
    right = torch.randn(1, channels, size // 4, size // 4)
    with torch.no_grad():
        return median_seconds(lambda: model.corr(left, right), repeats)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", action="store_true",
                        help="also time channels_last, oneDNN off and 1 thread")
    args = parser.parse_args()

    torch.manual_seed(0)
    model = DispNetC(1.0).eval()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"oneDNN {'on' if torch.backends.mkldnn.enabled else 'off'}")
    bound = matmul_gflops(max(5, args.repeats))
    print(f"compute bound: {MATMUL_SIZE}x{MATMUL_SIZE} float32 matmul {bound:.1f} GFLOP/s")
    for size in args.sizes:
        flops = layer_flops(model, size, size)
        total = sum(flops.values())
        seconds = time_forward(model, size, args.repeats)
        corr = time_correlation(model, size, args.repeats)
        rate = total / seconds / 1e9
        bound_now = matmul_gflops(max(5, args.repeats))  # again: the machine is shared
        print(f"\n1x3x{size}x{size}: {total / 1e9:.1f} GFLOP, forward {seconds:.3f} s "
              f"= {rate:.1f} GFLOP/s = {100 * rate / bound_now:.0f}% of matmul "
              f"({bound_now:.1f} GFLOP/s measured beside it)")
        print(f"  Correlation1D alone {corr * 1000:.1f} ms = {100 * corr / seconds:.1f}% of the "
              f"forward ({flops['corr'] / 1e9:.2f} GFLOP, {100 * flops['corr'] / total:.2f}% of "
              "the FLOPs)")
        if args.variants:
            variants = {
                "channels_last": lambda: time_forward(
                    model.to(memory_format=torch.channels_last), size, args.repeats, True),
            }
            for name, run in variants.items():
                print(f"  {name}: {run() / seconds:.2f} x the default time")
            model.to(memory_format=torch.contiguous_format)
            with mkldnn_enabled(False):
                print(f"  oneDNN off: {time_forward(model, size, args.repeats) / seconds:.2f} x")
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                print(f"  1 thread: {time_forward(model, size, args.repeats) / seconds:.2f} x")
            finally:
                torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
