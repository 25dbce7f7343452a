"""Disparity and image files.

Disparity is POSITIVE left-view disparity in every file and every array here; invalid pixels
are NaN in memory. Formats:

* PFM (FlyingThings3D, Middlebury): header ``PF`` (3 channels) or ``Pf`` (1 channel), then
  ``W H``, then a scale whose sign gives the byte order (negative = little-endian); float32
  rows stored bottom-up. Middlebury marks unknown disparity with inf, which
  :func:`read_disparity` turns into NaN.
* KITTI PNG: uint16, disparity = value / 256, value 0 = invalid.
* ``.npy``: a float H x W array, NaN = invalid.

Every error a user can cause (missing file, unreadable image, corrupt header, truncated data,
an unknown extension) raises FileNotFoundError or ``zole.cli.UserError`` (a ValueError) naming
the file; arrays a format cannot hold raise ValueError.

Every file zole writes (checkpoints, ONNX models) is written atomically (``atomic_write``): a
failed write leaves no partial file and keeps whatever was at the path before.

Only OpenCV and numpy: the torch-free deploy runtime (``zole.onnx_runtime``) imports it too,
and takes from here the smallest image the deploy pipeline accepts (``MIN_INPUT_SIZE``).
"""
import os
import secrets
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from zole.cli import UserError

KITTI_DISPARITY_SCALE = 256.0  # KITTI devkit: disparity = uint16 value / 256
_KITTI_MAX_VALUE = np.iinfo(np.uint16).max
_WHITESPACE = b" \t\r\n"


def _require_file(path: str, what: str) -> str:
    path = os.fspath(path)
    if os.path.isdir(path):
        raise UserError(f"{what} {path} is a folder, not a file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


# ----------------------------------------------------------------------------- PFM

def _next_token(data: bytes, pos: int, path: str, what: str):
    while pos < len(data) and data[pos] in _WHITESPACE:
        pos += 1
    start = pos
    while pos < len(data) and data[pos] not in _WHITESPACE:
        pos += 1
    if start == pos:
        raise UserError(f"{path}: corrupt PFM header, missing {what}")
    return data[start:pos], pos


def read_pfm(path) -> np.ndarray:
    """Read a PFM file: float32 H x W (``Pf``) or H x W x 3 (``PF``), top row first."""
    path = _require_file(path, "PFM file")
    with open(path, "rb") as handle:
        data = handle.read()
    magic, pos = _next_token(data, 0, path, "'PF'/'Pf' magic")
    if magic not in (b"PF", b"Pf"):
        raise UserError(f"{path}: not a PFM file (header starts {data[:8]!r}, "
                         f"expected 'PF' or 'Pf')")
    channels = 3 if magic == b"PF" else 1
    tokens = []
    for what in ("width", "height", "scale"):
        token, pos = _next_token(data, pos, path, what)
        tokens.append(token)
    try:
        width, height = int(tokens[0]), int(tokens[1])
        scale = float(tokens[2])
    except ValueError:
        raise UserError(f"{path}: corrupt PFM header, width/height/scale are "
                         f"{tokens[0]!r} {tokens[1]!r} {tokens[2]!r}") from None
    if width <= 0 or height <= 0 or scale == 0.0 or not np.isfinite(scale):
        raise UserError(f"{path}: corrupt PFM header, width {width}, height {height}, "
                         f"scale {scale} (need positive sizes and a non-zero scale)")
    pos += 1  # exactly one whitespace byte separates the scale from the raster
    count = width * height * channels
    available = len(data) - pos
    if available < 4 * count:
        raise UserError(f"{path}: truncated PFM data, {available} bytes for a "
                         f"{width}x{height}x{channels} float32 raster ({4 * count} bytes)")
    dtype = "<f4" if scale < 0 else ">f4"
    raster = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
    image = raster.reshape(height, width, channels)[::-1].astype(np.float32)
    return image[:, :, 0] if channels == 1 else image


def write_pfm(path, array, little_endian: bool = True) -> None:
    """Write H x W (``Pf``), H x W x 1 (``Pf``) or H x W x 3 (``PF``) as float32 PFM."""
    path = os.fspath(path)
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        magic = "Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = "PF"
    else:
        raise ValueError(f"{path}: PFM holds H x W or H x W x 3 arrays, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise ValueError(f"{path}: PFM holds numbers, got dtype {array.dtype}")
    height, width = array.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    scale = -1.0 if little_endian else 1.0
    body = np.ascontiguousarray(array[::-1], dtype=dtype).tobytes()
    with open(path, "wb") as handle:
        handle.write(f"{magic}\n{width} {height}\n{scale}\n".encode("ascii"))
        handle.write(body)


# ----------------------------------------------------------------------------- KITTI PNG

def read_kitti_disparity(path) -> np.ndarray:
    """Read a KITTI disparity PNG (uint16 / 256, 0 = invalid) as float32 with NaN."""
    path = _require_file(path, "disparity PNG")
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise UserError(f"{path}: OpenCV cannot read this file as an image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise UserError(f"{path}: a KITTI disparity PNG is single-channel uint16, got "
                         f"{raw.dtype} with shape {raw.shape}")
    disp = raw.astype(np.float32) / KITTI_DISPARITY_SCALE
    disp[raw == 0] = np.nan
    return disp


def write_kitti_disparity(path, array) -> None:
    """Write float disparity (NaN = invalid) as a KITTI uint16 PNG.

    Valid values must be finite, >= 0 and <= 65535/256; they are stored as
    ``max(1, round(256 d))`` so that a valid disparity below 1/512 px does not turn into the
    invalid code 0.
    """
    path = os.fspath(path)
    disp = np.asarray(array, dtype=np.float64)
    if disp.ndim != 2:
        raise ValueError(f"{path}: KITTI disparity must be H x W, got shape {disp.shape}")
    valid = ~np.isnan(disp)
    if np.isinf(disp).any():
        raise ValueError(f"{path}: KITTI PNG cannot hold inf disparity (use NaN for invalid)")
    if (disp[valid] < 0).any():
        raise ValueError(f"{path}: KITTI PNG cannot hold negative disparity "
                         f"(min {disp[valid].min():.3f}); disparity is positive in zole")
    if (disp[valid] * KITTI_DISPARITY_SCALE > _KITTI_MAX_VALUE + 0.5).any():
        raise ValueError(f"{path}: KITTI PNG holds disparity <= {_KITTI_MAX_VALUE / 256:.3f}, "
                         f"got {disp[valid].max():.3f}")
    raw = np.zeros(disp.shape, dtype=np.uint16)
    raw[valid] = np.clip(np.round(disp[valid] * KITTI_DISPARITY_SCALE), 1, _KITTI_MAX_VALUE)
    imwrite(path, raw)


# ----------------------------------------------------------------------------- dispatch

def read_disparity(path) -> np.ndarray:
    """Read ``.pfm``, ``.png`` (KITTI) or ``.npy`` disparity as float32 H x W, NaN = invalid.

    Non-finite values (Middlebury's inf for unknown) become NaN.
    """
    path = os.fspath(path)
    extension = os.path.splitext(path)[1].lower()
    if extension == ".pfm":
        disp = read_pfm(path)
        if disp.ndim != 2:
            raise UserError(f"{path}: disparity PFM must have 1 channel ('Pf'), got "
                             f"shape {disp.shape}")
    elif extension == ".png":
        disp = read_kitti_disparity(path)
    elif extension == ".npy":
        _require_file(path, "disparity file")
        try:
            disp = np.load(path, allow_pickle=False)
        except ValueError as error:
            raise UserError(f"{path}: not a readable .npy array ({error})") from None
        if disp.ndim != 2 or not np.issubdtype(disp.dtype, np.floating):
            raise UserError(f"{path}: disparity .npy must be a float H x W array, got "
                             f"{disp.dtype} with shape {disp.shape}")
        disp = disp.astype(np.float32)
    else:
        raise UserError(f"{path}: unknown disparity format {extension!r} "
                         f"(expected .pfm, .png or .npy)")
    disp = np.array(disp, dtype=np.float32)
    disp[~np.isfinite(disp)] = np.nan
    return disp


def write_disparity(path, array) -> None:
    """Write H x W disparity as ``.pfm`` (NaN kept), ``.png`` (KITTI) or ``.npy``."""
    path = os.fspath(path)
    array = np.asarray(array)
    if array.ndim != 2:
        raise ValueError(f"{path}: disparity must be H x W, got shape {array.shape}")
    extension = os.path.splitext(path)[1].lower()
    if extension == ".pfm":
        write_pfm(path, array)
    elif extension == ".png":
        write_kitti_disparity(path, array)
    elif extension == ".npy":
        np.save(path, array.astype(np.float32), allow_pickle=False)
    else:
        raise UserError(f"{path}: unknown disparity format {extension!r} "
                         f"(expected .pfm, .png or .npy)")


# ----------------------------------------------------------------------------- images

# The smallest side, in pixels, of an image the deploy pipeline accepts (zole.inference.predict,
# zole.onnx_runtime.StereoSession.predict, tools/infer_onnx.py). DispNetC halves the resolution
# six times (conv1 .. conv6: 1/64), so the deploy net resizes every image to ceil(H/64) 64 x
# ceil(W/64) 64. From 64 px on, that resize enlarges by less than 2x (1.97x at 65 px, 1x at
# every multiple of 64); below, by 64/H without bound (2x at 32 px, 8x at 8 px, 64x at 1 px),
# and the network sees an interpolated blur whose 1/64 bottleneck is a single cell. Equal to
# zole.models.dispnet.INPUT_MULTIPLE (a test checks it; this module must not import torch).
MIN_INPUT_SIZE = 64


def check_input_size(height: int, width: int, what: str = "the images") -> None:
    """``UserError`` unless both sides are at least ``MIN_INPUT_SIZE`` pixels."""
    if height < MIN_INPUT_SIZE or width < MIN_INPUT_SIZE:
        raise UserError(f"{what} are {width}x{height} (W x H); DispNetC needs at least "
                        f"{MIN_INPUT_SIZE} px per side (it downsamples {MIN_INPUT_SIZE}x, so "
                        "smaller images would only be enlarged and blurred)")


def quiet_opencv_logging() -> None:
    """Silence OpenCV's own log (its decoder warnings on stderr): zole's errors name the file,
    and stderr stays one line. ``cv2.utils.logging.setLogLevel`` in recent OpenCV,
    ``cv2.setLogLevel`` up to 4.12; an OpenCV with neither keeps its log (nothing breaks)."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    for module in (logging, cv2):
        set_level = getattr(module, "setLogLevel", None)
        if callable(set_level):
            set_level(getattr(module, "LOG_LEVEL_SILENT", 0))
            return


def imwrite(path: str, image: np.ndarray) -> None:
    """cv2.imwrite that raises ValueError naming the file instead of returning False."""
    try:
        ok = cv2.imwrite(path, image)
    except cv2.error as error:
        raise UserError(f"{path}: OpenCV cannot write this image ({error})") from None
    if not ok:
        raise UserError(f"{path}: OpenCV failed to write the image (check the extension "
                         f"and that the folder exists)")


def read_image(path) -> np.ndarray:
    """Read an image as BGR uint8 H x W x 3 (grey and 16-bit files are converted)."""
    path = _require_file(path, "image")
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise UserError(f"{path}: OpenCV cannot read this file as an image")
    return image


def write_image(path, image) -> None:
    """Write a BGR uint8 H x W x 3 image; the extension picks the format."""
    path = os.fspath(path)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{path}: expected a uint8 H x W x 3 BGR image, got {image.dtype} "
                         f"with shape {image.shape}")
    imwrite(path, image)


def read_pair(left_path, right_path):
    """Read a stereo pair; both views must have the same size."""
    left = read_image(left_path)
    right = read_image(right_path)
    if left.shape != right.shape:
        raise UserError(f"stereo pair size mismatch: {os.fspath(left_path)} is "
                         f"{left.shape[1]}x{left.shape[0]}, {os.fspath(right_path)} is "
                         f"{right.shape[1]}x{right.shape[0]} (W x H)")
    return left, right


# ----------------------------------------------------------------------------- viewing

def colorize_disparity(disp, max_disp=None) -> np.ndarray:
    """Disparity to a BGR uint8 picture (jet colour map, 0 = blue, ``max_disp`` = red).

    ``max_disp`` defaults to the largest finite value; NaN and inf are shown black.
    """
    disp = np.asarray(disp, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"colorize_disparity expects H x W, got shape {disp.shape}")
    valid = np.isfinite(disp)
    if max_disp is None:
        max_disp = float(disp[valid].max()) if valid.any() else 1.0
    if not max_disp > 0:
        max_disp = 1.0
    level = np.where(valid, np.clip(disp / max_disp, 0.0, 1.0), 0.0)
    picture = cv2.applyColorMap(np.round(level * 255).astype(np.uint8), cv2.COLORMAP_JET)
    picture[~valid] = 0
    return picture


def write_disparity_png(path, disp, max_disp=None) -> None:
    """Write :func:`colorize_disparity` of ``disp`` for people to look at (not for reading back)."""
    imwrite(os.fspath(path), colorize_disparity(disp, max_disp))


# ----------------------------------------------------------------------------- atomic writes

def check_parent_folder(path) -> None:
    """FileNotFoundError unless the folder ``path`` goes into exists."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")


@contextmanager
def atomic_write(path):
    """Yield a temporary path beside ``path``; on success it is fsynced and ``os.replace``d onto
    ``path``, on any failure it is removed and ``path`` is left as it was."""
    path = Path(path)
    check_parent_folder(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    with open(temporary, "xb"):
        pass
    try:
        yield temporary
        descriptor = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
