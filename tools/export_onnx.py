"""Export a DispNetC/DispNetS checkpoint to ONNX for onnxruntime and phones.

    export_onnx.py [--checkpoint CKPT] --output M.onnx [--raw] [--opset 18]
                   [--height H --width W]
                   [--quantize int8 [--calibration-pairs 32] [--calibration-dir DIR]]

Default: the whole deploy pipeline (inputs ``left``, ``right``: uint8 N x H x W x 3 BGR, any
size; output ``disparity``: float32 N x H x W, positive, at the input size; see
``zole.onnx_runtime``). ``--raw``: the bare network. ``--quantize int8``: static QDQ int8 for
phones (convolutions and correlation), calibrated by the recipe of ``zole.onnx.quantize``
(99.999th-percentile ranges, chosen by measurement; docs/int8.md) on ``--calibration-dir``, a folder of your own camera's
pairs (``left/`` + ``right/``, or ``NAME_L`` / ``NAME_R``) at the size the model will run at,
or else on PhoneStereo("train") pairs (at ``--height`` x ``--width`` when given): the int8 ranges of the flow-carrying layers follow the
disparities, so a model calibrated on small disparities clips larger ones. All logic is in
``zole.checkpoint.export_checkpoint`` and ``zole.onnx.export``; the output is checked
(writable, not the checkpoint) before the export starts, and its folder made. User errors end in
one line on stderr and exit code 2.
"""
import argparse
import os

from zole.checkpoint import DEFAULT_CHECKPOINT, QUANTIZATIONS, export_checkpoint
from zole.cli import UserError, check_writable_output, refuse_overwriting_inputs, run_cli
from zole.io import MIN_INPUT_SIZE
from zole.onnx.export import DEFAULT_CALIBRATION_PAIRS, DEFAULT_FLOAT_LAYERS, DEFAULT_OPSET


def main(argv) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n", 2)[2])
    parser.add_argument("--checkpoint", default=None,
                        help=f"checkpoint in any zole format (default: {DEFAULT_CHECKPOINT})")
    parser.add_argument("--output", required=True, help="the .onnx file to write")
    parser.add_argument("--raw", action="store_true",
                        help="export the bare network (inputs img0, img1: preprocessed float32 "
                             "N x 3 x H x W, H and W multiples of 64; output predict_flow1)")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                        help=f"ONNX opset (default {DEFAULT_OPSET}; the deploy pipeline needs "
                             ">= 18 for Resize antialias)")
    parser.add_argument("--height", type=int, help="fix the input height (static shapes)")
    parser.add_argument("--width", type=int, help="fix the input width (static shapes)")
    parser.add_argument("--quantize", choices=QUANTIZATIONS, default=None,
                        help="static int8 QDQ quantisation (zole.onnx.quantize)")
    parser.add_argument("--calibration-pairs", type=int, default=DEFAULT_CALIBRATION_PAIRS,
                        help="PhoneStereo('train') pairs to calibrate int8 ranges on, at "
                             "--height x --width for a static export, else 320 x 320 "
                             f"(default {DEFAULT_CALIBRATION_PAIRS}), or the first of "
                             "--calibration-dir")
    parser.add_argument("--calibration-dir", default=None,
                        help="calibrate int8 on this folder of your own pairs (left/ + right/, "
                             "or NAME_L / NAME_R images), at the size the model will run at "
                             "(default: PhoneStereo('train') pairs)")
    parser.add_argument("--float-layers", nargs="*", default=None, metavar="LAYER",
                        help="int8: the layers (Caffe names) kept float32 besides "
                             "predict_flow1 (default: the recipe's, "
                             f"{' '.join(DEFAULT_FLOAT_LAYERS)}); none, or the flag alone: "
                             "every other layer int8, 5-10%% faster, +0.03-0.04 px on the phone "
                             "test split and more lost on wide disparities (docs/int8.md)")
    args = parser.parse_args(argv)
    if (args.height is None) != (args.width is None):
        raise UserError("give both --height and --width for a static-shape export, or neither")
    size = None if args.height is None else (args.height, args.width)
    if size is not None and not args.raw and min(size) < MIN_INPUT_SIZE:
        raise UserError(f"--height {args.height} --width {args.width}: the deploy pipeline "
                        f"takes images of at least {MIN_INPUT_SIZE} px per side")
    if args.calibration_pairs < 1:
        raise UserError(f"--calibration-pairs must be >= 1, got {args.calibration_pairs}")
    if args.calibration_dir is not None:
        if args.quantize is None:
            raise UserError("--calibration-dir calibrates an int8 export; add --quantize int8")
        if not os.path.isdir(args.calibration_dir):
            raise UserError(f"--calibration-dir {args.calibration_dir}: no such folder")
    if args.float_layers is not None and args.quantize is None:
        raise UserError("--float-layers chooses what an int8 export keeps float32; add "
                        "--quantize int8")
    float_layers = [] if args.float_layers == ["none"] else args.float_layers
    check_writable_output(args.output, "--output")
    refuse_overwriting_inputs([("--output", args.output)], [("--checkpoint", args.checkpoint)])
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    written = export_checkpoint(args.output, args.checkpoint, raw=args.raw, opset=args.opset,
                                size=size, quantize=args.quantize,
                                calibration_pairs=args.calibration_pairs,
                                calibration_dir=args.calibration_dir,
                                float_layers=float_layers)
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    run_cli(main)
