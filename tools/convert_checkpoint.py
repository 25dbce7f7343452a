"""Convert a DispNetC/DispNetS checkpoint between formats: ``convert_checkpoint.py SRC DST``.

The formats follow the extensions (``zole.checkpoint.FORMATS``); all logic is in
``zole.checkpoint.convert_checkpoint``. ``--mean B G R`` gives the mean of a legacy Caffe net
without DataAugmentation layers. User errors end in one line on stderr and exit code 2.
"""
import argparse
import sys

from zole.checkpoint import FORMATS, USER_ERRORS, convert_checkpoint


def _format_table() -> str:
    rows = []
    for fmt in FORMATS:
        modes = "/".join(mode for mode, function in (("read", fmt.read), ("write", fmt.write))
                         if function is not None)
        rows.append(f"  {', '.join(fmt.suffixes):<24} {fmt.name} ({modes})")
    return "formats, chosen by extension:\n" + "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="Convert a DispNetC/DispNetS checkpoint between formats.\n"
                    "Caffe sources must match the model exactly (every blob, by layer name);\n"
                    "the architecture and width are read from the blob shapes.",
        epilog=_format_table(), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", help="checkpoint to read")
    parser.add_argument("dst", help="checkpoint to write (replaced atomically)")
    parser.add_argument("--mean", type=float, nargs=3, metavar=("B", "G", "R"),
                        help="per-channel mean of both images, BGR in 0..1 (image x 1/255), "
                             "for a Caffe net without DataAugmentation layers (a legacy V1 "
                             "net); refused for files that carry their own")
    args = parser.parse_args(argv)
    try:
        written = convert_checkpoint(args.src, args.dst, mean=args.mean)
    except USER_ERRORS as error:
        message = " ".join(str(error).split())
        print(f"convert_checkpoint: error: {message}", file=sys.stderr)
        return 2
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
