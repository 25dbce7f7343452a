"""Disparity of stereo pairs with an exported zole model in onnxruntime (no PyTorch needed).

    infer_onnx.py --model M.onnx --left L.png --right R.png --output D.pfm [--colorize D_vis.png]
    infer_onnx.py --model M.onnx --left-dir L/ --right-dir R/ --output-dir OUT/ [--format png]
    infer_onnx.py --model M.onnx --pairs-dir P/ --output-dir OUT/
                  (P/ holds left/ and right/, or NAME_L.png and NAME_R.png files)

Outputs are POSITIVE left-view disparity in pixels: ``.pfm`` (float32), ``.npy`` (float32) or
``.png`` (16-bit KITTI style, value = disparity x 256). ``--zoom r`` runs the model on the pair
resized by r and brings the disparity back (resized, divided by r): the paper's eq. (1) with
PyTorch's resampling (antialiased when shrinking, ``zole.zoom``), as ``tools/evaluate.py --model
M.onnx --zoom r`` and the training's pseudo ground truth zoom.
The latency of every pair (wall clock of resizing + onnxruntime) and their median are printed.
Images must be at least 64 px per side (``zole.io.MIN_INPUT_SIZE``); in a folder, two images
with one name (``a.png``, ``a.PNG``) are refused. Outputs are checked before the first pair
runs: they must be writable, must not be an input (file or folder) and must not collide.
Needs onnxruntime, numpy and OpenCV only (``pip install zole``; tqdm for the progress bar, if
installed). An int8 model warns once when the pairs are much wider than the pairs it was
calibrated on. User errors end in one line on stderr and exit code 2.
"""
import argparse
import math
import os
import statistics
import sys
import time

from zole.cli import (UserError, check_writable_output, refuse_colliding_outputs,
                      refuse_overwriting_inputs, run_cli)
from zole.io import quiet_opencv_logging
from zole.onnx_runtime import (DISPARITY_WRITERS, IMAGE_SUFFIXES, StereoSession, find_pairs,
                               read_pair, write_colorized, write_disparity)

try:
    from tqdm import tqdm
except ImportError:  # the bar is a convenience; inference runs without it
    tqdm = None

# An int8 model warns (once) on pairs more than this many times as wide as its calibration
# pairs: its flow-carrying ranges clip their disparities (docs/int8.md: calibrated at 320 px,
# the EPE change at 640 px is +1.2 px).
WIDER = 1.25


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


def _single_job(args):
    if args.left is None or args.right is None or args.output is None:
        raise UserError("one-pair mode needs --left, --right and --output")
    outputs = [("--output", args.output), ("--colorize", args.colorize)]
    for (flag, path), suffixes in zip(outputs, (DISPARITY_WRITERS, IMAGE_SUFFIXES)):
        if path is not None:
            check_writable_output(path, flag)
            if os.path.splitext(path)[1].lower() not in suffixes:
                raise UserError(f"{flag} {path}: unknown extension (expected "
                                f"{', '.join(suffixes)})")
    refuse_overwriting_inputs(outputs, [("--left", args.left), ("--right", args.right),
                                        ("--model", args.model)])
    refuse_colliding_outputs(outputs)
    name = os.path.splitext(os.path.basename(args.left))[0]
    return [(name, args.left, args.right, args.output, args.colorize)]


def _folder_jobs(args):
    if args.output_dir is None:
        raise UserError("folder mode needs --output-dir")
    folders = [("--output-dir", args.output_dir), ("--colorize-dir", args.colorize_dir)]
    for flag, path in folders:
        if path is not None:
            check_writable_output(path, flag, folder=True)
    pairs = find_pairs(args.left_dir, args.right_dir, args.pairs_dir)
    # Not even into an input folder: a PNG there replaces the input of that name, and any
    # image there is an input of the next run.
    refuse_overwriting_inputs(folders, [("an input folder", os.path.dirname(path))
                                        for _, left, right in pairs for path in (left, right)],
                              "outputs must not go into a folder of input images")
    jobs = [(name, left, right, os.path.join(args.output_dir, f"{name}.{args.format}"),
             None if args.colorize_dir is None else os.path.join(args.colorize_dir,
                                                                  f"{name}.png"))
            for name, left, right in pairs]
    # --colorize-dir equal to --output-dir is fine for .pfm/.npy, not for --format png.
    refuse_colliding_outputs((flag, path) for job in jobs
                             for flag, path in (("--output-dir", job[3]),
                                                ("--colorize-dir", job[4])))
    refuse_overwriting_inputs([("--output-dir", job[3]) for job in jobs]
                              + [("--colorize-dir", job[4]) for job in jobs],
                              [("--model", args.model)])
    return jobs


def _jobs(args):
    """(name, left, right, output, colour picture or None) for every pair to run; every output
    checked before any work: writable, not an input, no two alike."""
    folder_mode = any(getattr(args, key) is not None
                      for key in ("left_dir", "right_dir", "pairs_dir", "output_dir",
                                  "colorize_dir"))
    single_mode = any(getattr(args, key) is not None
                      for key in ("left", "right", "output", "colorize"))
    if folder_mode == single_mode:
        raise UserError("give either --left, --right and --output (one pair) or --output-dir "
                        "with --left-dir/--right-dir or --pairs-dir (a folder), not both")
    if not (math.isfinite(args.zoom) and args.zoom > 0):
        raise UserError(f"--zoom must be a positive number, got {args.zoom:g}")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be >= 1, got {args.threads}")
    return _single_job(args) if single_mode else _folder_jobs(args)


def _make_folders(jobs) -> None:
    for job in jobs:
        for path in job[3:]:
            if path is not None:
                os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)


def main(argv) -> int:
    args = _parser().parse_args(argv)
    # OpenCV logs its own decoder errors; ours names the file, and stderr stays one line.
    quiet_opencv_logging()
    jobs = _jobs(args)
    session = StereoSession(args.model, threads=args.threads)
    _make_folders(jobs)
    folder_mode = args.output is None
    bar = tqdm(total=len(jobs), unit="pair", file=sys.stderr) if folder_mode and tqdm else None
    say = bar.write if bar is not None else print
    latencies = []
    calibrated, warned = session.calibration_size, False
    for name, left_path, right_path, output, picture in jobs:
        left, right = read_pair(left_path, right_path)
        if calibrated is not None and not warned and left.shape[1] > WIDER * calibrated[1]:
            warned = True
            say(f"warning: this int8 model was calibrated on pairs {calibrated[1]} px wide; "
                  f"{left.shape[1]} px wide pairs have larger disparities than its int8 ranges "
                  "cover (re-export with --calibration-dir of such pairs, or use the float32 "
                  "model)", file=sys.stderr)
        start = time.perf_counter()
        try:
            disparity = session.predict(left, right, zoom=args.zoom)
        except UserError as error:  # too small, or not the size of a static-shape model
            raise UserError(f"{left_path}: {error}") from None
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
