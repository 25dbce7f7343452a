"""GraphLaplacianLayer cost against a DispNetC-encoder yardstick at Zoom and Learn's training batch.

    .venv/bin/python benchmarks/graph_laplacian_bench.py [--repeats 5] [--threads 1] [--quick] [--device cpu]
        [--backend auto]
    .venv/bin/python benchmarks/graph_laplacian_bench.py --compare-backends [--model] [--quick] ...

Target (the layer's specification): graph building + forward + backward for a 6 x 1 x 640 x 640
batch (6144 graphs of 400 vertices) <= 10 % of the yardstick's forward + backward on the same
batch, with a peak extra memory under 1 GiB.

The yardstick is DispNetC's encoder as a plain conv stack, its layer shapes read from the model's
Caffe table (``DispNetC.layer_spec``): conv1 7x7/2 3->64 and conv2 5x5/2 64->128 on both images
(batch 12), then conv3 5x5/2 256->256 on conv2a || conv2b (256 channels, standing in for the
145-channel [corr, conv_redir] concat; correlation is left out), conv3_1, conv4, conv4_1, conv5,
conv5_1, conv6 and conv6_1, each followed by the leaky ReLU 0.1; backward includes the weight
gradients. The graph term runs on two inputs:

* ``synthetic scene``: piecewise-planar disparities with a textured BGR image, a blurred current
  prediction with smooth artefacts and a noisy pseudo ground truth -- the kind of maps training
  sees, where most patches have a small eps;
* ``uniform noise``: every exemplar random in its range, so every patch's eps^2 exceeds the
  denormal limit and every vertex pair has to be visited: the worst case.

Times are medians (``_timing.median_time``, one warm-up); the two heavy cases run
``min(repeats, 3)`` times, in rounds that alternate yardstick, scene and noise so that each
ratio to the yardstick is taken within one round. Peak extra memory is the growth of the resident set of a
fresh process while it runs one forward + backward on inputs it loaded beforehand (Linux /proc
high-water mark, reset before the run; CPU), or
``torch.cuda.max_memory_allocated`` above the inputs (CUDA). The machine may be shared: compare
ratios within one run, not figures across runs. The default of one thread gives steadier
per-core figures there (OpenMP fork/join per operation stalls when the other core is busy).

``--compare-backends`` times the layer's fast backends against each other instead (forward +
backward, median CPU and wall time, rounds alternating the backends) on a CPU training batch's
target crops (2 x 1 x 256^2: 288 patches) and on the training batch (6144 patches), synthetic
scenes or, with ``--model``, the training's own inputs: the shipped model's prediction S on
PhoneStereo crops as pred and curr, its zoomed prediction (eq. 1, r = 1.5) as fine.
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn.functional as F
from torch import nn

from _timing import median_time
from layers.graph_laplacian import BACKENDS, graph_laplacian_loss, graph_laplacian_reference, resolve_backend
from zole.config import ZoleConfig
from zole.models.dispnet import LEAKY_SLOPE, DispNetC

_YARDSTICK_SHARED = ("conv1", "conv2")  # applied to the left and the right image
_YARDSTICK_TAIL = ("conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv5_1", "conv6", "conv6_1")
_HEAVY_REPEATS = 3  # the yardstick and the worst case take seconds per run


def _training_shape(quick):
    """(batch, height, width) of ZOLE's training batch (6 x 640 x 640), a quarter of it if quick."""
    config = ZoleConfig()
    height, width = config.crop
    if quick:
        return 2, height // 4, width // 4
    return config.batch_size, height, width


def synthetic_scene(batch, height, width, seed=0, device="cpu"):
    """(pred, left, curr, fine) like a training batch: B x 1 x H x W disparities, B x 3 x H x W BGR.

    Disparity: a slanted background plane with 40 nearer slanted rectangles or ellipses (10..80 px);
    left: a colour per object, shading, periodic texture and noise (sigma 3); curr: the disparity
    blurred (7 x 7 box) with 30 smooth bumps of up to +-5 px; fine: the disparity plus noise
    (sigma 0.3); pred: curr plus noise (sigma 0.5).
    """
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                          indexing="ij")
    disparity = torch.empty(batch, 1, height, width)
    left = torch.empty(batch, 3, height, width)
    for b in range(batch):
        disparity[b, 0] = 8 + 0.01 * x + 0.02 * y
        left[b] = (torch.rand(3, 1, 1, generator=g) * 200 + 30) * (0.8 + 0.2 * torch.sin(x / 37 + y / 53))
        depths = torch.rand(40, generator=g) * 70 + 10
        for depth in depths.sort().values.tolist():  # far to near: nearer objects occlude
            cy, cx, ry, rx, shape, slant = torch.rand(6, generator=g).tolist()
            cy, cx, ry, rx = cy * height, cx * width, 10 + ry * height / 5, 10 + rx * width / 5
            if shape < 0.5:
                inside = ((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2 <= 1
            else:
                inside = ((y - cy).abs() <= ry) & ((x - cx).abs() <= rx)
            disparity[b, 0] = torch.where(inside, depth + (x - cx) * (slant - 0.5) * 0.05, disparity[b, 0])
            shading = 0.85 + 0.15 * torch.cos(x / (5 + 20 * slant) + y / 11)
            left[b] = torch.where(inside, (torch.rand(3, 1, 1, generator=g) * 220 + 20) * shading, left[b])
    left = (left + 3 * torch.randn(left.shape, generator=g)).clamp(0, 255)
    curr = F.avg_pool2d(F.pad(disparity, (3, 3, 3, 3), mode="replicate"), 7, stride=1)
    for b in range(batch):
        for _ in range(30):
            cy, cx, radius, amplitude = torch.rand(4, generator=g).tolist()
            cy, cx, radius = cy * height, cx * width, 3 + 6 * radius
            curr[b, 0] += 10 * (amplitude - 0.5) * torch.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * radius**2))
    fine = disparity + 0.3 * torch.randn(disparity.shape, generator=g)
    pred = curr + 0.5 * torch.randn(curr.shape, generator=g)
    return tuple(t.to(device) for t in (pred, left, curr, fine))


def noise_inputs(batch, height, width, seed=0, device="cpu"):
    """(pred, left, curr, fine) uniform in 0..80 px and 0..255: the graph term's worst case."""
    g = torch.Generator().manual_seed(seed)
    pred, curr, fine = (torch.rand(batch, 1, height, width, generator=g) * 80 for _ in range(3))
    left = torch.rand(batch, 3, height, width, generator=g) * 255
    return tuple(t.to(device) for t in (pred, left, curr, fine))


class EncoderYardstick(nn.Module):
    """DispNetC's encoder conv1 .. conv6_1 as a plain conv stack (see the module docstring)."""

    def __init__(self):
        super().__init__()

        def conv(name, in_channels):
            spec = DispNetC.layer_spec(name)
            return nn.Conv2d(in_channels, spec.num_output, spec.kernel_size, spec.stride, spec.pad)

        channels = 3
        self.shared = nn.ModuleList()
        for name in _YARDSTICK_SHARED:
            self.shared.append(conv(name, channels))
            channels = self.shared[-1].out_channels
        channels *= 2  # conv2a || conv2b
        self.tail = nn.ModuleList()
        for name in _YARDSTICK_TAIL:
            self.tail.append(conv(name, channels))
            channels = self.tail[-1].out_channels

    def forward(self, left, right):
        x = torch.cat([left, right], dim=0)
        for layer in self.shared:
            x = F.leaky_relu(layer(x), LEAKY_SLOPE)
        x = torch.cat(x.chunk(2, dim=0), dim=1)
        for layer in self.tail:
            x = F.leaky_relu(layer(x), LEAKY_SLOPE)
        return x


def _shape_text(tensor):
    return "x".join(str(d) for d in tensor.shape)


def _graph_fwd(inputs, backend):
    with torch.no_grad():
        graph_laplacian_loss(*inputs, backend=backend)


def _graph_fwd_bwd(inputs, backend):
    pred = inputs[0].detach().requires_grad_(True)
    graph_laplacian_loss(pred, *inputs[1:], backend=backend).backward()


def _yardstick_fwd(model, left, right):
    with torch.no_grad():
        model(left, right)


def _yardstick_fwd_bwd(model, left, right):
    model.zero_grad(set_to_none=True)
    model(left, right).sum().backward()


def _rss_kib(field):
    """VmRSS (now) or VmHWM (high-water mark) of this process from /proc, in KiB (Linux)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _measure_memory_child(path, case, threads, backend):
    """Run in a fresh process: growth of the resident set (MB) during one forward + backward.

    The high-water mark is reset first (Linux clear_refs 5), so the peaks of importing torch and
    loading the inputs do not hide the run's own.
    """
    torch.set_num_threads(threads)
    inputs = torch.load(path, weights_only=True)
    model = EncoderYardstick() if case == "yardstick" else None
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")
    start = _rss_kib("VmRSS")
    if model is not None:
        _yardstick_fwd_bwd(model, *inputs)
    else:
        _graph_fwd_bwd(inputs, backend)
    print((_rss_kib("VmHWM") - start) / 1024.0)


def _peak_extra_mb(case, inputs, device, backend):
    if device.type == "cuda":
        model = EncoderYardstick().to(device) if case == "yardstick" else None
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        if model is not None:
            _yardstick_fwd_bwd(model, *inputs)
        else:
            _graph_fwd_bwd(inputs, backend)
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "inputs.pt")
        torch.save(tuple(t.cpu() for t in inputs), path)
        command = [sys.executable, os.path.abspath(__file__), "--memory-child", path, case,
                   str(torch.get_num_threads()), backend]
        result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"memory measurement of {case} failed:\n{result.stderr}")
    return float(result.stdout.strip().splitlines()[-1])


def _once(fn):
    """(wall, CPU) seconds of one call of ``fn`` (no warm-up). CPU time of this process does not
    count the time the scheduler gives to other processes on a shared machine."""
    cpu = time.process_time()
    wall = median_time(fn, repeats=1, warmup=0)
    return wall, time.process_time() - cpu


def bench_graph_laplacian(repeats=5, quick=False, device="cpu", memory=True, backend="auto"):
    """Rows (dicts: name, shape, fwd_ms, fwd_bwd_ms, peak_extra_mem_mb, runs, vs_yardstick,
    vs_yardstick_cpu).

    fwd: the loss under torch.no_grad(); fwd_bwd: the loss with pred requiring a gradient, then
    backward (graph building included in both). vs_yardstick: median over rounds of this case's
    fwd_bwd wall time over the yardstick's, both timed in the same round (rounds alternate the
    cases, so a change of the machine's load affects both sides of a ratio alike);
    vs_yardstick_cpu: the same with this process's CPU time. The reference row (one run
    on 25 patches) also carries full_batch_estimate_s: its time scaled to the batch's patches.
    """
    device = torch.device(device)
    batch, height, width = _training_shape(quick)
    heavy = min(repeats, _HEAVY_REPEATS)
    scene = synthetic_scene(batch, height, width, device=device)
    noise = noise_inputs(batch, height, width, device=device)
    model = EncoderYardstick().to(device)
    g = torch.Generator().manual_seed(1)
    left, right = (torch.rand(batch, 3, height, width, generator=g).mul_(255).to(device) for _ in range(2))

    scene_fwd = median_time(lambda: _graph_fwd(scene, backend), repeats)
    scene_fwd_bwd = median_time(lambda: _graph_fwd_bwd(scene, backend), repeats)
    noise_fwd = median_time(lambda: _graph_fwd(noise, backend), heavy)
    yardstick_fwd = median_time(lambda: _yardstick_fwd(model, left, right), heavy)
    _yardstick_fwd_bwd(model, left, right)  # warm-up
    _graph_fwd_bwd(noise, backend)
    rounds = []
    for _ in range(heavy):
        rounds.append((_once(lambda: _yardstick_fwd_bwd(model, left, right)),
                       _once(lambda: _graph_fwd_bwd(scene, backend)),
                       _once(lambda: _graph_fwd_bwd(noise, backend))))
    yardstick_fwd_bwd = statistics.median(r[0][0] for r in rounds)

    def versus(case):  # median over rounds of (case / yardstick), wall and CPU time
        return tuple(statistics.median(r[case][kind] / r[0][kind] for r in rounds) for kind in (0, 1))

    scene_vs, noise_vs = versus(1), versus(2)

    # The dense reference on a few patches only: it is a Python loop over patches.
    small = synthetic_scene(1, 100, 100, device=device)
    pred = small[0].detach().requires_grad_(True)
    reference_s = _once(lambda: graph_laplacian_reference(pred, *small[1:]).backward())[0]
    patches = (small[0].shape[2] // 20) * (small[0].shape[3] // 20)

    def peak(case, inputs):
        return _peak_extra_mb(case, inputs, device, backend) if memory else None

    return [
        dict(name="fast, synthetic scene", shape=_shape_text(scene[0]), runs=repeats,
             fwd_ms=scene_fwd * 1e3, fwd_bwd_ms=scene_fwd_bwd * 1e3, peak_extra_mem_mb=peak("graph", scene),
             vs_yardstick=scene_vs[0], vs_yardstick_cpu=scene_vs[1]),
        dict(name="fast, uniform noise (worst case)", shape=_shape_text(noise[0]), runs=heavy,
             fwd_ms=noise_fwd * 1e3, fwd_bwd_ms=statistics.median(r[2][0] for r in rounds) * 1e3,
             peak_extra_mem_mb=peak("graph", noise), vs_yardstick=noise_vs[0], vs_yardstick_cpu=noise_vs[1]),
        dict(name=f"reference (dense L), {patches} patches", shape=_shape_text(small[0]), runs=1,
             fwd_ms=None, fwd_bwd_ms=reference_s * 1e3, peak_extra_mem_mb=None,
             vs_yardstick=reference_s / yardstick_fwd_bwd, vs_yardstick_cpu=None,
             full_batch_estimate_s=reference_s * (batch * (height // 20) * (width // 20)) / patches),
        dict(name="DispNetC encoder yardstick", shape=f"{_shape_text(left)} x2", runs=heavy,
             fwd_ms=yardstick_fwd * 1e3, fwd_bwd_ms=yardstick_fwd_bwd * 1e3,
             peak_extra_mem_mb=peak("yardstick", (left, right)), vs_yardstick=1.0, vs_yardstick_cpu=1.0),
    ]


def model_inputs(batch, height, width, seed=0, device="cpu"):
    """(pred, left, curr, fine) as ZOLE training builds them for ``batch`` target crops:
    the shipped model's prediction S as pred and curr, its zoomed prediction (r = 1.5) as fine."""
    from zole.checkpoint import load_checkpoint
    from zole.data import PhoneStereo
    from zole.inference import predict_tensor

    torch.manual_seed(seed)
    model = load_checkpoint(None)
    data = PhoneStereo("train", num_pairs=batch, height=height, width=width)
    items = [data[i] for i in range(batch)]
    left, right = (torch.stack([torch.as_tensor(item[side]).permute(2, 0, 1) for item in items]).float()
                   for side in ("left", "right"))
    with torch.no_grad():
        fine = predict_tensor(model, left, right, zoom=1.5)
        current = predict_tensor(model, left, right)
    return tuple(t.to(device) for t in (current, left, current.clone(), fine))


def compare_backends(backends, quick=False, model=False, repeats=5, device="cpu"):
    """Rows (case, patches, {backend: (median CPU s, median wall s)}, windows / offsets CPU-time
    ratio, the sweep backend "torch" takes) of forward + backward, rounds alternating backends."""
    batch, height, width = _training_shape(quick)
    crop = 256 // 4 if quick else 256
    make = model_inputs if model else synthetic_scene
    kind = "model" if model else "synthetic"
    cases = [(f"{kind}, CPU training crops", make(2, crop, crop, device=device)),
             (f"{kind}, training batch", make(batch, height, width, device=device))]
    rows = []
    for name, inputs in cases:
        for backend in backends:  # warm-up (numba compiles on first use)
            _graph_fwd_bwd(inputs, backend)
        rounds = 3 if "batch" in name else repeats
        times = {backend: [] for backend in backends}
        for _ in range(rounds):
            for backend in backends:
                times[backend].append(_once(lambda: _graph_fwd_bwd(inputs, backend)))
        medians = {b: (statistics.median(t[1] for t in v), statistics.median(t[0] for t in v)) for b, v in times.items()}
        ratio = None
        if "offsets" in times and "windows" in times:
            ratio = statistics.median(w[1] / o[1] for w, o in zip(times["windows"], times["offsets"]))
        rows.append(dict(name=name, shape=_shape_text(inputs[0]), runs=rounds, times=medians, ratio=ratio,
                         torch_picks=_torch_pick(inputs)))
    return rows


def _torch_pick(inputs):
    """The sweep that backend "torch" runs on these inputs (recorded, not timed)."""
    from layers.graph_laplacian import offsets, windows

    picked, saved = [], (offsets.sweep, windows.sweep)
    for module in (offsets, windows):
        def recording(*args, sweep=module.sweep, name=module.__name__.split(".")[-1], **kwargs):
            picked.append(name)
            return sweep(*args, **kwargs)
        module.sweep = recording
    try:
        _graph_fwd(inputs, "torch")
    finally:
        offsets.sweep, windows.sweep = saved
    return picked[0] if picked else "-"


def _format(value, pattern):
    return "-" if value is None else pattern.format(value)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per light case (median)")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads for torch (default 1)")
    parser.add_argument("--quick", action="store_true", help="quarter-size smoke run, not figures to report")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    fast = [name for name in BACKENDS if name != "reference"]
    parser.add_argument("--backend", default="auto", choices=fast, help="the layer's backend to time (default auto)")
    parser.add_argument("--compare-backends", nargs="*", metavar="BACKEND", choices=fast,
                        help="time these backends against each other instead (default: offsets windows torch "
                             "and numba where it runs)")
    parser.add_argument("--model", action="store_true",
                        help="with --compare-backends: the shipped model's predictions as inputs (training's)")
    parser.add_argument("--memory-child", nargs=4, metavar=("PATH", "CASE", "THREADS", "BACKEND"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child:
        path, case, threads, backend = args.memory_child
        _measure_memory_child(path, case, int(threads), backend)
        return
    if args.repeats < 1 or args.threads < 1:
        parser.error(f"--repeats and --threads must be >= 1, got {args.repeats} and {args.threads}")
    torch.set_num_threads(args.threads)
    backend = resolve_backend(args.backend, args.device)
    print(f"device {args.device}, graph layer: backend {backend!r}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.1f}"
          f"{' (quick sizes)' if args.quick else ''}\n")
    if args.compare_backends is not None:
        backends = args.compare_backends or ["offsets", "windows", "torch"] + (
            ["numba"] if resolve_backend("auto", args.device) == "numba" else [])
        _print_comparison(compare_backends(backends, args.quick, args.model, args.repeats, args.device))
        return
    rows = bench_graph_laplacian(args.repeats, args.quick, args.device, memory=not args.no_memory, backend=backend)
    header = (f"{'case':<36} {'shape':<20} {'runs':>4} {'fwd ms':>10} {'fwd+bwd ms':>11} {'peak extra MB':>14} "
              f"{'vs yardstick':>13} {'(CPU time)':>11}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['name']:<36} {r['shape']:<20} {r['runs']:>4} {_format(r['fwd_ms'], '{:.0f}'):>10} "
              f"{_format(r['fwd_bwd_ms'], '{:.0f}'):>11} {_format(r['peak_extra_mem_mb'], '{:.0f}'):>14} "
              f"{_format(r['vs_yardstick'], '{:.1%}'):>13} {_format(r['vs_yardstick_cpu'], '{:.1%}'):>11}")
    reference = next(r for r in rows if "full_batch_estimate_s" in r)
    print(f"\nreference extrapolated to the full batch: {reference['full_batch_estimate_s']:.0f} s "
          f"(target for the fast path: fwd+bwd <= 10 % of the yardstick, peak extra memory < 1024 MB)")


def _print_comparison(rows):
    backends = list(rows[0]["times"])
    header = (f"{'case':<30} {'shape':<14} {'runs':>4} " + " ".join(f"{b + ' s':>14}" for b in backends)
              + f" {'windows/offsets':>16} {'torch runs':>11}")
    print("forward + backward, median CPU time (wall time) in seconds\n" + header)
    print("-" * len(header))
    for r in rows:
        cells = " ".join(f"{f'{c:.3f} ({w:.3f})':>14}" for c, w in r["times"].values())
        print(f"{r['name']:<30} {r['shape']:<14} {r['runs']:>4} {cells} {_format(r['ratio'], '{:.2f}'):>16} "
              f"{r['torch_picks']:>11}")


if __name__ == "__main__":
    main()
