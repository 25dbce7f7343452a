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
from zole.inference import predict
from zole.models import DispNetC
from zole.onnx.export import export_onnx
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--width", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--no-plain", action="store_true",
                        help="skip the export without the CPU rewrites")
    args = parser.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    model = DispNetC(args.width).eval()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}, "
          f"{args.threads} thread(s), DispNetC width {args.width}; medians of {args.repeats}, "
          f"interleaved; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="bench_onnx_") as folder:
        optimized = export_onnx(model, Path(folder) / "deploy.onnx")
        plain = None if args.no_plain else export_onnx(model, Path(folder) / "plain.onnx",
                                                       optimize=False)
        for size in args.sizes:
            left = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            right = np.roll(left, -8, axis=1)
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
            print(f"  {'':26s} {'wall s':>8s} {'CPU s':>8s} {'CPU/bound':>10s} "
                  f"{'CPU/pytorch':>12s}")
            for name in functions:
                if name == "matmul":
                    continue
                print(f"  {name:26s} {wall[name]:8.3f} {cpu[name]:8.3f} "
                      f"{cpu[name] / bound:10.2f} {cpu[name] / cpu['pytorch']:12.2f}")
            if args.profile:
                profile_table(optimized, left, right, args.threads, folder)


if __name__ == "__main__":
    main()
