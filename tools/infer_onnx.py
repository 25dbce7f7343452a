"""Disparity of stereo pairs with an exported zole model in onnxruntime (no PyTorch needed).

    infer_onnx.py --model M.onnx --left L.png --right R.png --output D.pfm [--colorize D_vis.png]
    infer_onnx.py --model M.onnx --left-dir L/ --right-dir R/ --output-dir OUT/ [--format png]
    infer_onnx.py --model M.onnx --pairs-dir P/ --output-dir OUT/
                  (P/ holds left/ and right/, or NAME_L.png and NAME_R.png files)

Outputs are POSITIVE left-view disparity in pixels: ``.pfm`` (float32), ``.npy`` (float32) or
``.png`` (16-bit KITTI style, value = disparity x 256). ``--zoom r`` runs the model on the pair
resized by r (OpenCV INTER_LINEAR) and brings the disparity back (resized, divided by r).
The latency of every pair (wall clock of resizing + onnxruntime) and their median are printed.
Needs onnxruntime, numpy and OpenCV only (tqdm for the progress bar, if installed). User
errors end in one line on stderr and exit code 2.
"""
import argparse
import os
import statistics
import sys
import time

import cv2

from zole.cli import UserError, run_cli
from zole.onnx_runtime import (DISPARITY_WRITERS, StereoSession, find_pairs, read_pair,
                               write_colorized, write_disparity)

try:
    from tqdm import tqdm
except ImportError:  # the bar is a convenience; inference runs without it
    tqdm = None


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n", 2)[2])
    parser.add_argument("--model", required=True, help="deploy model (tools/export_onnx.py)")
    single = parser.add_argument_group("one pair")
    single.add_argument("--left", help="left image")
    single.add_argument("--right", help="right image")
    single.add_argument("--output", help="disparity file: .pfm, .png (16-bit KITTI) or .npy")
    single.add_argument("--colorize", help="also write a colour picture of the disparity")
    folder = parser.add_argument_group("a folder of pairs")
    folder.add_argument("--left-dir", help="left images (paired with --right-dir by name)")
    folder.add_argument("--right-dir", help="right images")
    folder.add_argument("--pairs-dir", help="folder with left/ and right/, or NAME_L / NAME_R")
    folder.add_argument("--output-dir", help="where NAME.<format> is written")
    folder.add_argument("--format", choices=[s.lstrip(".") for s in DISPARITY_WRITERS],
                        default="pfm", help="disparity format in folder mode (default pfm)")
    folder.add_argument("--colorize-dir", help="also write NAME.png colour pictures here")
    parser.add_argument("--zoom", type=float, default=1.0,
                        help="test-time zoom ratio r (default 1: none)")
    parser.add_argument("--threads", type=int, default=None,
                        help="onnxruntime intra-op threads (default: one per core)")
    return parser


def _jobs(args):
    """(name, left, right, output, colour picture or None) for every pair to run."""
    folder_mode = any(getattr(args, key) is not None
                      for key in ("left_dir", "right_dir", "pairs_dir", "output_dir"))
    single_mode = any(getattr(args, key) is not None
                      for key in ("left", "right", "output", "colorize"))
    if folder_mode == single_mode:
        raise UserError("give either --left, --right and --output (one pair) or --output-dir "
                        "with --left-dir/--right-dir or --pairs-dir (a folder), not both")
    if single_mode:
        if args.left is None or args.right is None or args.output is None:
            raise UserError("one-pair mode needs --left, --right and --output")
        name = os.path.splitext(os.path.basename(args.left))[0]
        return [(name, args.left, args.right, args.output, args.colorize)]
    if args.output_dir is None:
        raise UserError("folder mode needs --output-dir")
    pairs = find_pairs(args.left_dir, args.right_dir, args.pairs_dir)
    for folder in (args.output_dir, args.colorize_dir):
        if folder is not None:
            os.makedirs(folder, exist_ok=True)
    return [(name, left, right, os.path.join(args.output_dir, f"{name}.{args.format}"),
             None if args.colorize_dir is None else os.path.join(args.colorize_dir,
                                                                  f"{name}.png"))
            for name, left, right in pairs]


def main(argv) -> int:
    args = _parser().parse_args(argv)
    # OpenCV logs its own decoder errors; ours names the file, and stderr stays one line.
    cv2.setLogLevel(0)
    jobs = _jobs(args)
    session = StereoSession(args.model, threads=args.threads)
    folder_mode = args.output is None
    bar = tqdm(total=len(jobs), unit="pair", file=sys.stderr) if folder_mode and tqdm else None
    say = bar.write if bar is not None else print
    latencies = []
    for name, left_path, right_path, output, picture in jobs:
        left, right = read_pair(left_path, right_path)
        start = time.perf_counter()
        disparity = session.predict(left, right, zoom=args.zoom)
        latencies.append(time.perf_counter() - start)
        write_disparity(output, disparity)
        if picture is not None:
            write_colorized(picture, disparity)
        say(f"{name}: {left.shape[1]}x{left.shape[0]}, {1000 * latencies[-1]:.1f} ms -> {output}")
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    print(f"{len(latencies)} pair(s), median latency {1000 * statistics.median(latencies):.1f} ms"
          f" (threads: {args.threads or 'default'}, zoom {args.zoom:g})")
    return 0


if __name__ == "__main__":
    run_cli(main)
