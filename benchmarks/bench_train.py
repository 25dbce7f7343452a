#!/usr/bin/env python
"""Seconds per iteration of Algorithm 1 (`zole`) vs fine-tuning on synthetic pairs only
(`dispnetc-80`) at the same batch, half of it target pairs (issue target: ratio <= 1.5).

The only extra work of a target pair over a synthetic pair is the zoomed forward (eq. 1,
no gradient) and the graph Laplacian term. `zole-s` (the zoomed forward without the graph) runs
too: its ratio is the floor that no graph implementation can go below. The modes alternate
iteration by iteration (a shared machine's changes of speed hit all alike); medians of several
iterations in one run, and the spread of the per-iteration ratios.

    python benchmarks/bench_train.py [--checkpoint CKPT] [--crop 256] [--batch 4] [--iterations 10]

The model is the shipped checkpoint by default: the graph's cost depends on the disparities
it is built from (the epsilon of each patch), so a random network would measure another case.
Also printed: the two extra parts alone on the target half of the batch, the graph term both
with the layer's compiled CPU loops (numba, its default on CPU) and with its torch sweeps.
"""
import argparse
import statistics
import time

import torch

from layers.graph_laplacian import resolve_backend
from layers import graph_laplacian_loss
from zole.checkpoint import load_checkpoint
from zole.inference import predict_tensor
from zole.models import build_model
from zole.training.engine import Distributed
from zole.training.stream import BatchStream
from zole.training.zole_train import ZoleRun, make_step
from zole.data import InMemoryCache, MixedStereo, PhoneStereo, SyntheticStereo
import dataclasses


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    parser.add_argument("--width", type=float, default=None,
                        help="instead: a randomly initialised DispNetC of this width (e.g. 1.0, "
                             "the paper's); its disparities are not a trained model's, so the "
                             "graph's share is only indicative")
    parser.add_argument("--crop", type=int, default=256)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = build_model("DispNetC", args.width) if args.width else load_checkpoint(args.checkpoint)
    for p in model.parameters():
        p.requires_grad_(True)
    size = (args.crop, args.crop)
    # a batch of exactly half target pairs: alternate target / synthetic in the list
    target = InMemoryCache(PhoneStereo("train", num_pairs=args.batch, height=args.crop, width=args.crop))
    synthetic = InMemoryCache(SyntheticStereo(args.batch, args.crop, args.crop))

    class Alternating(MixedStereo):
        def _shuffle(self, epoch):
            import numpy as np
            n = self.num_target
            return np.ravel(np.stack([np.arange(n), n + np.arange(n)], 1))

    optimizer = torch.optim.Adam(model.parameters(), lr=0)
    steps = {}
    for mode in ("dispnetc-80", "zole-s", "zole"):
        run = ZoleRun()
        run = dataclasses.replace(run, zole=dataclasses.replace(run.zole, mode=mode, crop=size, batch_size=args.batch))
        data = synthetic if mode == "dispnetc-80" else Alternating(target, synthetic)
        stream = BatchStream(data, args.batch, 0, shuffle=False)
        steps[mode] = make_step(run, model, model, stream, Distributed())
    # The modes alternate iteration by iteration, so that a change in the machine's speed
    # (a shared host) affects both alike; each ratio below comes from one such run.
    times = {mode: [] for mode in steps}
    for it in range(args.iterations + 1):
        for mode, step in steps.items():
            began = time.perf_counter()
            loss = step(it % 2)["loss"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if it:  # the first is warm-up
                times[mode].append(time.perf_counter() - began)
    rows = {mode: statistics.median(seconds) for mode, seconds in times.items()}
    ratios = {mode: [z / d for z, d in zip(times[mode], times["dispnetc-80"])] for mode in ("zole-s", "zole")}
    # the extra parts alone, on the target half of a batch
    batch = BatchStream(Alternating(target, synthetic), args.batch, 0, shuffle=False).batch(0)
    is_target = ~batch["is_synthetic"]
    left, right = batch["left"][is_target], batch["right"][is_target]
    # The graph term with the layer's CPU loops (numba) and with its torch sweeps, alternating.
    paths = ["numba", "torch"] if resolve_backend("auto", left.device) == "numba" else ["torch"]
    zoom_times, graph_times = [], {path: [] for path in paths}
    for it in range(args.iterations + 1):
        began = time.perf_counter()
        fine = predict_tensor(model, left, right, zoom=1.5)
        middle = time.perf_counter()
        current = predict_tensor(model, left, right).requires_grad_(True)
        if it:
            zoom_times.append(middle - began)
        for path in paths:
            began_graph = time.perf_counter()
            graph_laplacian_loss(current, left, current.detach(), fine, backend=path).backward()
            if it:
                graph_times[path].append(time.perf_counter() - began_graph)
    print(f"DispNetC width {model.width}, batch {args.batch} of {args.crop}x{args.crop} "
          f"(zole: half target pairs), median of {args.iterations} iterations, {torch.get_num_threads()} threads")
    print(f"{'mode':<14}{'s/iteration':>12}")
    for mode, seconds in rows.items():
        print(f"{mode:<14}{seconds:>12.3f}")
    print(f"{'  zoom forward':<14}{statistics.median(zoom_times):>12.3f}")
    for path, seconds in graph_times.items():
        name = "CPU loops" if path == "numba" else "torch sweeps"
        print(f"{'  graph f+b':<14}{statistics.median(seconds):>12.3f}  ({name})")
    for mode, note in (("zole-s", "the zoomed forward alone: the floor"), ("zole", "target <= 1.5")):
        print(f"ratio {mode} / dispnetc-80: {rows[mode] / rows['dispnetc-80']:.2f} ({note}); "
              f"per iteration: median {statistics.median(ratios[mode]):.2f}, "
              f"range {min(ratios[mode]):.2f} .. {max(ratios[mode]):.2f}")


if __name__ == "__main__":
    main()
