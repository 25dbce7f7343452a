"""onnxruntime (float32, CPU) against PyTorch eager for the DispNetC deploy pipeline (not a test).

For each size: ``zole.inference.predict`` in PyTorch, the exported deploy model in onnxruntime
(``zole.onnx.export_onnx``, with the CPU rewrites of ``zole.onnx.optimize``) and the same
export without the rewrites, all on one uint8 pair, plus a 2048 x 2048 float32 ``torch.matmul``
(the compute bound: FLOPs of the layer table, ``bench_model.layer_flops``, over the matmul
rate). Calls are interleaved round by round; medians of ``--repeats``. Both clocks are shown:
wall time and the process's CPU time. On a shared machine the wall clock measures the load as
much as the code; with one thread the CPU time does not (it still suffers cache and SMT
contention), so the ratios are taken on CPU time. ``--profile`` adds onnxruntime's
per-operator profile (SessionOptions.enable_profiling), aggregated by op type and by node.

    .venv/bin/python benchmarks/bench_onnx.py [--sizes 768 1024] [--width 1.0] [--repeats 5]
                                              [--threads 1] [--profile] [--no-plain]
    .venv/bin/python benchmarks/bench_onnx.py --int8 [--checkpoint CKPT] [--sizes 320 768]

``--int8``: the int8 QDQ model (``zole.onnx.quantize``, calibrated on ``--calibration-pairs``
PhoneStereo("train") pairs) against float32 onnxruntime, and with ``--checkpoint`` (trained
weights) the EPE change on PhoneStereo("test") against PhoneGroundTruth("test").
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict

import numpy as np
import onnxruntime
import torch

from bench_model import MATMUL_SIZE, layer_flops
from zole.checkpoint import load_checkpoint
from zole.inference import predict
from zole.models import DispNetC
from zole.onnx.export import DEFAULT_CALIBRATION_PAIRS, export_onnx
from zole.onnx_runtime import StereoSession


def interleaved(functions: Dict[str, Callable[[], object]], repeats: int):
    """(wall, cpu) median seconds of each function, called round by round after a warm-up."""
    for function in functions.values():
        function()
    wall = {name: [] for name in functions}
    cpu = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            function()
            cpu[name].append(time.process_time() - start_cpu)
            wall[name].append(time.perf_counter() - start_wall)
    return ({name: statistics.median(values) for name, values in wall.items()},
            {name: statistics.median(values) for name, values in cpu.items()})


def profile_table(model_path: Path, left, right, threads: int, folder: str, runs: int = 2,
                  top: int = 12):
    """onnxruntime's per-operator profile of ``runs`` calls after one warm-up call: kernel
    milliseconds per call by op type and for the slowest nodes."""
    session = StereoSession(model_path, threads=threads, profile=os.path.join(folder, "profile"))
    for _ in range(runs + 1):
        session.run(left, right)
    events = json.loads(Path(session.end_profiling()).read_text())
    seen = set()
    by_type, by_node, kinds = collections.Counter(), collections.Counter(), {}
    for event in events:
        if event.get("cat") != "Node" or not event["name"].endswith("_kernel_time"):
            continue
        if event["name"] not in seen:  # the first call of every node is the warm-up's
            seen.add(event["name"])
            continue
        node, op_type = event["name"][: -len("_kernel_time")], event["args"]["op_name"]
        by_type[op_type] += event["dur"] / 1000.0 / runs
        by_node[node] += event["dur"] / 1000.0 / runs
        kinds[node] = op_type
    total = sum(by_type.values())
    print(f"  onnxruntime profile (wall time, {runs} calls): kernels {total:.0f} ms per call")
    for op_type, ms in by_type.most_common(top):
        print(f"    {op_type:26s} {ms:8.1f} ms {100 * ms / total:5.1f}%")
    print("  slowest nodes:")
    for node, ms in by_node.most_common(top):
        print(f"    {node[:56]:56s} {kinds[node]:16s} {ms:7.1f} ms")


def compare_float(model, args, folder, rng) -> None:
    """onnxruntime (with and without the rewrites) against PyTorch and the compute bound."""
    optimized = export_onnx(model, Path(folder) / "deploy.onnx")
    plain = None if args.no_plain else export_onnx(model, Path(folder) / "plain.onnx",
                                                   optimize=False)
    for size in args.sizes:
        left, right = _pair(rng, size)
        total = sum(layer_flops(model, size, size).values())
        a = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
        b = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
        functions = {"pytorch": lambda: predict(model, left, right)}
        sessions = {"onnxruntime": StereoSession(optimized, threads=args.threads)}
        if plain is not None:
            sessions["onnxruntime, no rewrites"] = StereoSession(plain, threads=args.threads)
        for name, session in sessions.items():
            functions[name] = lambda session=session: session.run(left, right)
        functions["matmul"] = lambda: torch.matmul(a, b)
        wall, cpu = interleaved(functions, args.repeats)
        rate = 2.0 * MATMUL_SIZE ** 3 / cpu["matmul"]
        bound = total / rate
        print(f"\n{size}x{size}: {total / 1e9:.1f} GFLOP; float32 matmul {rate / 1e9:.1f} "
              f"GFLOP/s (CPU time) -> compute bound {bound:.3f} s")
        print(f"  {'':26s} {'wall s':>8s} {'CPU s':>8s} {'CPU/bound':>10s} {'CPU/pytorch':>12s}")
        for name in functions:
            if name != "matmul":
                print(f"  {name:26s} {wall[name]:8.3f} {cpu[name]:8.3f} "
                      f"{cpu[name] / bound:10.2f} {cpu[name] / cpu['pytorch']:12.2f}")
        if args.profile:
            profile_table(optimized, left, right, args.threads, folder)


def compare_int8(model, args, folder, rng) -> None:
    """int8 QDQ (zole.onnx.quantize) against float32 onnxruntime: latency at ``--sizes`` and,
    for a trained ``--checkpoint``, the EPE on PhoneStereo("test") (PhoneGroundTruth)."""
    from zole.onnx.quantize import evaluate_quantization, quantize_int8
    float_model = export_onnx(model, Path(folder) / "float.onnx")
    folded = export_onnx(model, Path(folder) / "folded.onnx", fold_weights=True)
    int8_model = quantize_int8(folded, Path(folder) / "int8.onnx",
                               calibration_pairs=args.calibration_pairs)
    for size in args.sizes:
        left, right = _pair(rng, size)
        sessions = {"float32": StereoSession(float_model, threads=args.threads),
                    "int8": StereoSession(int8_model, threads=args.threads)}
        functions = {name: (lambda session=session: session.run(left, right))
                     for name, session in sessions.items()}
        wall, cpu = interleaved(functions, args.repeats)
        print(f"\n{size}x{size}: float32 {wall['float32']:.3f} s wall {cpu['float32']:.3f} s CPU;"
              f" int8 {wall['int8']:.3f} s wall {cpu['int8']:.3f} s CPU; int8 speed-up "
              f"{cpu['float32'] / cpu['int8']:.2f}x (CPU time)")
        if args.profile:
            profile_table(int8_model, left, right, args.threads, folder)
    if args.checkpoint:
        result = evaluate_quantization(float_model, int8_model, threads=args.threads)
        print(f"\nPhoneStereo('test'), {result['pairs']:.0f} pairs: EPE float32 "
              f"{result['epe_float32']:.3f} px, int8 {result['epe_int8']:.3f} px (change "
              f"{result['epe_int8'] - result['epe_float32']:+.3f}); median latency "
              f"{result['seconds_float32'] * 1000:.1f} / {result['seconds_int8'] * 1000:.1f} ms")


def _pair(rng, size):
    left = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return left, np.ascontiguousarray(np.roll(left, -8, axis=1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--width", type=float, default=1.0,
                        help="DispNetC width of the random model (without --checkpoint)")
    parser.add_argument("--checkpoint", help="time (and with --int8 evaluate) this model")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--no-plain", action="store_true",
                        help="skip the export without the CPU rewrites")
    parser.add_argument("--int8", action="store_true",
                        help="compare the int8 model with float32 instead of PyTorch")
    parser.add_argument("--calibration-pairs", type=int, default=DEFAULT_CALIBRATION_PAIRS)
    args = parser.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    model = (load_checkpoint(args.checkpoint) if args.checkpoint
             else DispNetC(args.width).eval())
    print(f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}, "
          f"{args.threads} thread(s), {model.arch} width {model.width}"
          f"{' from ' + args.checkpoint if args.checkpoint else ' (random weights)'}; medians "
          f"of {args.repeats}, interleaved; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="bench_onnx_") as folder:
        (compare_int8 if args.int8 else compare_float)(model, args, folder,
                                                       np.random.default_rng(0))


if __name__ == "__main__":
    main()
