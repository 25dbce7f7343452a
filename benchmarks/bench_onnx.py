"""Every figure of issue 16 in one run: int8 against float32 onnxruntime, onnxruntime against
PyTorch eager, the compute bound, thread scaling and the int8 EPE change (not a test).

Rows (``--sizes``, default 768 and 1024; CPU time, medians of ``--repeats`` interleaved calls
after a warm-up, every ratio taken between calls of the same run):

- int8 QDQ (``zole.onnx.quantize``, the default recipe) against float32 onnxruntime, both the
  deploy export of ``--checkpoint`` (default: the shipped model), and beside it the same
  ranges with every layer int8 but predict_flow1 (``tools/export_onnx.py --float-layers
  none``);
- the EPE change of int8 (both) (``zole.onnx.quantize.int8_accuracy``, as ``tools/evaluate.py
  --model`` measures it) on the target test split (phone), the source test split (synthetic)
  and, with ``--real-pairs DIR``, a folder of real pairs (``--dataset folder``);
- onnxruntime float32 against PyTorch eager (``zole.inference.predict``) for a random-weight
  DispNetC of ``--width`` (default 1.0);
- onnxruntime float32 against the compute bound: the FLOPs of the layer table
  (``bench_model.layer_flops``) at the rate of a 2048 x 2048 float32 ``torch.matmul``;
- onnxruntime float32 with ``--scaling-threads`` (default 2) against 1 thread, at the largest
  size: the only row on wall time (CPU time adds the threads up).

On a shared machine the wall clock measures the load as much as the code; with one thread the
CPU time does not (it still suffers cache and memory contention). The header names the CPU
model and its SIMD flags (/proc/cpuinfo), which decide onnxruntime's int8 kernels: without
AVX-512 VNNI / AVX-VNNI, x86 multiplies u8 x s8 with vpmaddubsw. ``--profile`` adds
onnxruntime's per-operator profile (SessionOptions.enable_profiling) of both int8 and float32.

    .venv/bin/python benchmarks/bench_onnx.py [--sizes 768 1024] [--repeats 3] [--profile]
                                              [--checkpoint CKPT] [--real-pairs DIR]
                                              [--skip-accuracy] [--skip-pytorch]
    .venv/bin/python benchmarks/bench_onnx.py --int8-study [--checkpoint CKPT]
    .venv/bin/python benchmarks/bench_onnx.py --range-study [--range-size 640]

``--int8-study``: the calibration methods compared and the per-layer sensitivity sweep of
``zole.onnx.quantize`` (about 20 minutes on one core), the measurements its defaults come
from. ``--range-study`` (about 8 minutes): what a calibration covers, int8 calibrated on phone
or source pairs and on phone pairs of two sizes, each tested on the splits of the others.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import onnxruntime
import torch

from bench_model import MATMUL_SIZE, layer_flops
from zole.checkpoint import load_checkpoint
from zole.inference import predict
from zole.models import DispNetC
from zole.onnx.export import export_onnx
from zole.onnx_runtime import StereoSession

# The /proc/cpuinfo flags that pick onnxruntime's (MLAS) float32 and int8 kernels.
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx_vnni", "avx512f", "avx512bw",
              "avx512vl", "avx512_vnni", "amx_int8", "asimd", "asimddp", "i8mm", "sve")


def cpu_description() -> str:
    """'MODEL, N cores; SIMD: flags' from /proc/cpuinfo (platform.processor() elsewhere)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "cpu model", "hardware") and value.strip():
            model = value.strip()
        elif key in ("flags", "features"):
            flags |= set(value.split())
    simd = " ".join(flag for flag in SIMD_FLAGS if flag in flags) or "unknown"
    return f"{model}, {os.cpu_count()} logical cores; SIMD: {simd}"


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


def profile_table(model_path: Path, left, right, folder: str, runs: int = 2, top: int = 14):
    """onnxruntime's per-operator profile (1 thread) of ``runs`` calls after a warm-up call:
    kernel milliseconds per call by op type, and the slowest nodes (markdown lines)."""
    session = StereoSession(model_path, threads=1, profile=os.path.join(folder, "profile"))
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
    lines = [f"kernels {total:.1f} ms per call (wall, {runs} calls)", "",
             "| op type | ms | share |", "|---|---:|---:|"]
    lines += [f"| {op} | {ms:.1f} | {100 * ms / total:.1f}% |" for op, ms in
              by_type.most_common(top)]
    lines += ["", "| slowest nodes | op | ms |", "|---|---|---:|"]
    lines += [f"| {node[:60]} | {kinds[node]} | {ms:.1f} |" for node, ms in
              by_node.most_common(top)]
    return lines


def one_node_session(graph) -> onnxruntime.InferenceSession:
    """An onnxruntime session (1 thread, CPU) of a hand-made ``onnx`` graph."""
    from onnx import helper
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=9)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    return onnxruntime.InferenceSession(model.SerializeToString(), options,
                                        providers=["CPUExecutionProvider"])


def gemm_sessions(m: int, k: int, n: int, rng):
    """(session, feed) of onnxruntime's (MLAS) float32 GEMM (MatMul) and of its uint8 x int8
    GEMM (QLinearMatMul) of an (m x k) by (k x n) product, random operands."""
    from onnx import TensorProto, helper, numpy_helper
    scalars = [numpy_helper.from_array(np.array(value, dtype), name) for name, value, dtype in (
        ("sa", 0.02, np.float32), ("za", 128, np.uint8), ("sb", 0.01, np.float32),
        ("zb", 0, np.int8), ("sy", 0.5, np.float32), ("zy", 128, np.uint8))]
    float_graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["y"])], "gemm",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])],
        [numpy_helper.from_array(rng.standard_normal((k, n)).astype(np.float32), "b")])
    int8_graph = helper.make_graph(
        [helper.make_node("QLinearMatMul", ["a", "sa", "za", "b", "sb", "zb", "sy", "zy"], ["y"])],
        "qgemm", [helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k])],
        [helper.make_tensor_value_info("y", TensorProto.UINT8, [m, n])],
        [numpy_helper.from_array(rng.integers(-127, 128, (k, n), dtype=np.int8), "b")] + scalars)
    return ((one_node_session(float_graph), {"a": rng.standard_normal((m, k)).astype(np.float32)}),
            (one_node_session(int8_graph), {"a": rng.integers(0, 256, (m, k), dtype=np.uint8)}))


def gemm_ceiling(repeats: int) -> str:
    """The int8 speed-up's ceiling on this CPU: onnxruntime's (MLAS) uint8 x int8 GEMM
    (QLinearMatMul) against its float32 GEMM (MatMul), 1 thread, one 2048^3 product each."""
    n = MATMUL_SIZE
    (float_session, float_feed), (int8_session, int8_feed) = gemm_sessions(
        n, n, n, np.random.default_rng(0))
    _, cpu = interleaved({"float32": lambda: float_session.run(None, float_feed),
                          "int8": lambda: int8_session.run(None, int8_feed)}, repeats)
    rate = {name: 2.0 * n ** 3 / seconds / 1e9 for name, seconds in cpu.items()}
    return (f"| int8 GEMM vs float32 GEMM in onnxruntime, {n}³, the ceiling of the int8 "
            f"speed-up | {cpu['float32'] / cpu['int8']:.2f}x ({rate['int8']:.0f} / "
            f"{rate['float32']:.0f} GOP/s) | - |")


def _pair(rng, size):
    left = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return left, np.ascontiguousarray(np.roll(left, -8, axis=1))


def int8_rows(args, folder, rng) -> List[str]:
    """int8 against float32 onnxruntime (and the EPE change) for the checkpoint."""
    from zole.onnx.quantize import (DEFAULT_CALIBRATION, calibrate, calibration_reader,
                                    int8_accuracy, quantize_with_ranges)
    model = load_checkpoint(args.checkpoint)
    label = f"{model.arch} width {model.width:g} ({Path(args.checkpoint or 'shipped').name})"
    float_model = export_onnx(model, Path(folder) / "float.onnx")
    folded = export_onnx(model, Path(folder) / "folded.onnx", fold_weights=True)
    # the recipe (quantize_int8's) and, from the same ranges, every layer int8 but
    # predict_flow1 (tools/export_onnx.py --float-layers none)
    ranges = calibrate(folded, DEFAULT_CALIBRATION, reader=calibration_reader())
    int8_model = quantize_with_ranges(folded, Path(folder) / "int8.onnx", ranges)
    every_int8 = quantize_with_ranges(folded, Path(folder) / "int8_all.onnx", ranges, ())
    rows, profiles = [], []
    speedups, every_speedups = [], []
    for size in args.sizes:
        left, right = _pair(rng, size)
        sessions = {"float32": StereoSession(float_model, threads=1),
                    "int8": StereoSession(int8_model, threads=1),
                    "every": StereoSession(every_int8, threads=1)}
        _, cpu = interleaved({name: (lambda session=session: session.run(left, right))
                              for name, session in sessions.items()}, args.repeats)
        speedups.append(f"{cpu['float32'] / cpu['int8']:.2f}x ({cpu['float32']:.3f} s / "
                        f"{cpu['int8']:.3f} s)")
        every_speedups.append(f"{cpu['float32'] / cpu['every']:.2f}x ({cpu['every']:.3f} s)")
        if args.profile:
            for name, path in (("int8", int8_model), ("float32", float_model)):
                profiles += ["", f"#### {name}, {label}, {size}x{size}, 1 thread", ""]
                profiles += profile_table(path, left, right, folder)
    sizes = " / ".join(f"{size}²" for size in args.sizes)
    rows.append(f"| int8 QDQ vs float32 onnxruntime, {label}, {sizes} | "
                f"{' / '.join(speedups)} faster | >= 2.0x |")
    rows.append(f"| the same, every layer int8 but predict_flow1 (`--float-layers none`), {sizes} "
                f"| {' / '.join(every_speedups)} faster | >= 2.0x |")
    if not args.skip_accuracy:
        splits = [("target test split (phone test)", "phone", "test", None),
                  ("source test split (synthetic test)", "synthetic", "test", None)]
        if args.real_pairs:
            splits.append((f"real pairs ({args.real_pairs})", "folder", "test", args.real_pairs))
        for title, kind, split, root in splits:
            result = int8_accuracy({"float32": float_model, "int8": int8_model,
                                    "every": every_int8}, kind, split, root, args.eval_pairs)
            before, after = result["float32"]["epe"], result["int8"]["epe"]
            every = result["every"]["epe"]
            pairs = int(result["int8"]["pairs"])
            goal = "<= 0.1 px" if kind == "phone" else "- (measured)"
            rows.append(f"| EPE change of int8, {title}, {pairs} pairs | {after - before:+.3f} px"
                        f" ({before:.3f} -> {after:.3f}; every layer int8: {every - before:+.3f}"
                        f" px) | {goal} |")
    return rows, profiles


STUDY_METHODS = ("minmax", "entropy", "percentile:99.5", "percentile:99.9", "percentile:99.99",
                 "percentile")


def int8_study(args, folder) -> List[str]:
    """The calibration comparison (EPE change of each method on the phone val and test
    splits) and the per-layer sensitivity sweep (phone val; ``DEFAULT_CALIBRATION`` ranges):
    what ``DEFAULT_CALIBRATION`` and ``DEFAULT_FLOAT_LAYERS`` were chosen from."""
    from zole.onnx.quantize import (CALIBRATION_CONFIDENCE, DEFAULT_CALIBRATION,
                                    DEFAULT_CALIBRATION_PAIRS, DEFAULT_FLOAT_LAYERS, calibrate,
                                    choose_calibration, int8_accuracy, pair_errors,
                                    pooled_epe, quantize_with_ranges, sensitivity_sweep)
    model = load_checkpoint(args.checkpoint)
    folded = export_onnx(model, Path(folder) / "folded.onnx", fold_weights=True)
    ranges, paths = {}, {}
    for index, method in enumerate(STUDY_METHODS):
        ranges[method] = calibrate(folded, method, DEFAULT_CALIBRATION_PAIRS)
        paths[method] = quantize_with_ranges(folded, Path(folder) / f"study_{index}.onnx",
                                             ranges[method])
    test = int8_accuracy({"float32": folded, **paths}, "phone", "test")  # float32 run once
    errors = pair_errors({"float32": folded, **paths}, "phone", "val",
                         num_pairs=args.study_val_pairs)
    float_errors = errors.pop("float32")
    chosen, margins = choose_calibration(float_errors, errors)
    float_val = pooled_epe(float_errors)
    level = f"{100 * CALIBRATION_CONFIDENCE:.0f}%"
    lines = [f"Calibration on {DEFAULT_CALIBRATION_PAIRS} PhoneStereo('train') pairs; "
             f"float layers {list(DEFAULT_FLOAT_LAYERS)}; EPE change of int8 against float32 "
             f"(phone val, {len(float_errors)} pairs, float32 EPE {float_val:.3f}; phone test); "
             f"'vs {DEFAULT_CALIBRATION}': how much closer to float32 on val than the default "
             f"(negative: closer), with its {level} paired-bootstrap interval over the val pairs",
             "", f"| calibration | phone val | vs {DEFAULT_CALIBRATION} ({level} interval) "
             "| phone test |", "|---|---:|---:|---:|"]
    for method in STUDY_METHODS:
        change = pooled_epe(errors[method]) - float_val
        test_change = test[method]["epe"] - test["float32"]["epe"]
        observed, low, high = margins[method]
        lines.append(f"| {method} | {change:+.3f} | {observed:+.3f} ({low:+.3f} .. {high:+.3f})"
                     f" | {test_change:+.3f} |")
    closest = min(margins, key=lambda method: margins[method][0])
    rule = ("The rule (zole.onnx.quantize.choose_calibration): the method closest to float32 "
            "on val replaces the default only if its interval lies below zero. ")
    if closest == DEFAULT_CALIBRATION:
        rule += f"The default, {closest}, is the closest: it stays."
    elif chosen == closest:
        rule += f"{closest}'s does: DEFAULT_CALIBRATION should become {closest!r}."
    else:
        rule += (f"{closest}'s does not (the pairs do not resolve its margin): "
                 f"DEFAULT_CALIBRATION stays {DEFAULT_CALIBRATION!r}.")
    lines += ["", rule]
    for path in paths.values():
        path.unlink()
    float_epe = int8_accuracy({"float32": folded}, "phone", "val")["float32"]["epe"]
    sweep = sensitivity_sweep(folded, ranges.get(DEFAULT_CALIBRATION) or calibrate(
        folded, DEFAULT_CALIBRATION), folder)
    everything = sweep.pop("")
    lines += ["", f"Sensitivity sweep ({DEFAULT_CALIBRATION}; phone val; float32 EPE "
              f"{float_epe:.3f}, every layer int8 {everything:.3f}): EPE with one layer kept "
              "float32, most sensitive first", "", "| layer kept float32 | EPE | won back |",
              "|---|---:|---:|"]
    lines += [f"| {layer} | {value:.3f} | {everything - value:+.3f} |"
              for layer, value in sorted(sweep.items(), key=lambda item: item[1])]
    return lines


def float_rows(args, folder, rng) -> List[str]:
    """onnxruntime float32 against PyTorch eager, the compute bound and thread scaling."""
    torch.manual_seed(0)
    model = DispNetC(args.width).eval()
    path = export_onnx(model, Path(folder) / "random.onnx")
    session = StereoSession(path, threads=1)
    versus, bound_share, rows = [], "", []
    for size in args.sizes:
        left, right = _pair(rng, size)
        a, b = torch.randn(MATMUL_SIZE, MATMUL_SIZE), torch.randn(MATMUL_SIZE, MATMUL_SIZE)
        functions = {"onnxruntime": lambda: session.run(left, right),
                     "matmul": lambda: torch.matmul(a, b)}
        if not args.skip_pytorch:
            functions["pytorch"] = lambda: predict(model, left, right)
        _, cpu = interleaved(functions, args.repeats)
        if "pytorch" in cpu:
            versus.append(f"{cpu['pytorch'] / cpu['onnxruntime']:.2f}x ({cpu['pytorch']:.2f} s"
                          f" / {cpu['onnxruntime']:.2f} s)")
        rate = 2.0 * MATMUL_SIZE ** 3 / cpu["matmul"]
        bound = sum(layer_flops(model, size, size).values()) / rate
        bound_share = (f"{bound / cpu['onnxruntime']:.2f} of the matmul rate at {size}² "
                       f"({rate / 1e9:.0f} GFLOP/s; {cpu['onnxruntime'] / bound:.2f}x the bound)")
    sizes = " / ".join(f"{size}²" for size in args.sizes)
    if versus:
        rows.append(f"| onnxruntime float32 vs PyTorch eager, width {args.width:g}, {sizes} | "
                    f"{' / '.join(versus)} faster | >= 1.2x |")
    rows.append(f"| onnxruntime float32, share of the float32 compute bound | {bound_share} | "
                ">= 0.85 |")
    left, right = _pair(rng, args.sizes[-1])
    threaded = StereoSession(path, threads=args.scaling_threads)
    wall, _ = interleaved({"1": lambda: session.run(left, right),
                           "n": lambda: threaded.run(left, right)}, args.repeats)
    rows.append(f"| {args.scaling_threads} threads vs 1 thread, onnxruntime float32, width "
                f"{args.width:g}, {args.sizes[-1]}² (wall; load average "
                f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores) | "
                f"{wall['1'] / wall['n']:.2f}x ({wall['1']:.2f} s / {wall['n']:.2f} s) | >= 1.8x |")
    return rows


def range_study(args, folder) -> List[str]:
    """What a calibration covers: the int8 ranges of the flow-carrying layers (the decoder's
    flows and the features that carry them) scale with the disparities, so a model calibrated
    on one range of disparities clips larger ones. EPE change of int8 against float32 (the
    default recipe, ``DEFAULT_CALIBRATION_PAIRS`` calibration pairs), calibrated on each data
    and tested on each split:

    - the source test split, calibrated on phone pairs (the default) or on source pairs;
    - the phone test split at 320² (the embedded size) and at ``--range-size`` (default 640²,
      twice the disparities), calibrated on phone pairs of either size."""
    from zole.data import PhoneStereo
    from zole.data.factory import make_dataset
    from zole.onnx.quantize import (DEFAULT_CALIBRATION, DEFAULT_CALIBRATION_PAIRS,
                                    CalibrationReader, calibrate, int8_accuracy,
                                    quantize_with_ranges)
    model = load_checkpoint(args.checkpoint)
    float_model = export_onnx(model, Path(folder) / "float.onnx")
    folded = export_onnx(model, Path(folder) / "folded.onnx", fold_weights=True)
    pairs, big = DEFAULT_CALIBRATION_PAIRS, args.range_size
    calibrations = {
        "phone 320²": PhoneStereo("train", num_pairs=pairs),
        f"phone {big}²": PhoneStereo("train", num_pairs=pairs, height=big, width=big),
        "source 320²": make_dataset("synthetic", "train", num_pairs=pairs)}
    models = {}
    for name, data in calibrations.items():
        ranges = calibrate(folded, reader=CalibrationReader(data))
        models[name] = quantize_with_ranges(folded, Path(folder) / f"{len(models)}.onnx", ranges)
    tests = (("source test, 320²", "synthetic", (320, 320), None, ("phone 320²", "source 320²")),
             ("phone test, 320²", "phone", (320, 320), None, ("phone 320²", f"phone {big}²")),
             (f"phone test, {big}²", "phone", (big, big), args.range_pairs,
              ("phone 320²", f"phone {big}²")))
    lines = [f"{DEFAULT_CALIBRATION} on {pairs} pairs of each calibration data; EPE change of "
             "int8 against float32", "",
             "| test split | float32 EPE | calibrated on | EPE change |", "|---|---:|---|---:|"]
    for title, kind, size, count, names in tests:
        result = int8_accuracy({"float32": float_model, **{name: models[name] for name in names}},
                               kind, "test", None, count, size=size)
        base = result["float32"]["epe"]
        for name in names:
            lines.append(f"| {title}, {int(result[name]['pairs'])} pairs | {base:.3f} | {name} | "
                         f"{result[name]['epe'] - base:+.3f} px |")
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[768, 1024])
    parser.add_argument("--width", type=float, default=1.0,
                        help="DispNetC width of the random model timed against PyTorch")
    parser.add_argument("--checkpoint", help="the model quantised (default: the shipped one)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scaling-threads", type=int, default=2)
    parser.add_argument("--eval-pairs", type=int, default=None,
                        help="pairs of each test split (default: all)")
    parser.add_argument("--real-pairs", help="a folder of real pairs to measure the EPE on")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument("--skip-pytorch", action="store_true")
    parser.add_argument("--study-val-pairs", type=int, default=192,
                        help="--int8-study: PhoneStereo('val') pairs the methods are compared on")
    parser.add_argument("--int8-study", action="store_true",
                        help="print the calibration comparison and the sensitivity sweep only")
    parser.add_argument("--range-study", action="store_true",
                        help="print what a calibration covers only: int8 calibrated on phone "
                             "or source pairs, and on phone pairs of two sizes")
    parser.add_argument("--range-size", type=int, default=640,
                        help="--range-study: the larger phone size (default 640)")
    parser.add_argument("--range-pairs", type=int, default=24,
                        help="--range-study: phone test pairs at --range-size (default 24)")
    args = parser.parse_args()

    torch.set_num_threads(1)
    print(f"CPU: {cpu_description()}")
    print(f"torch {torch.__version__}, onnxruntime {onnxruntime.__version__}; 1 thread unless "
          f"stated, CPU time, medians of {args.repeats} interleaved calls; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the start\n")
    rng = np.random.default_rng(0)
    for flag, study in ((args.int8_study, int8_study), (args.range_study, range_study)):
        if flag:
            with tempfile.TemporaryDirectory(prefix="bench_onnx_") as folder:
                print("\n".join(study(args, folder)))
            return
    with tempfile.TemporaryDirectory(prefix="bench_onnx_") as folder:
        int8, profiles = int8_rows(args, folder, rng)
        rows = (["| figure | measured | goal |", "|---|---|---|"] + int8
                + [gemm_ceiling(args.repeats)] + float_rows(args, folder, rng))
    print("\n".join(rows))
    if profiles:
        print("\n### onnxruntime per-operator profiles\n" + "\n".join(profiles))


if __name__ == "__main__":
    main()
