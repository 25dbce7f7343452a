"""Torch-free deploy runtime of an exported zole model: onnxruntime, numpy and OpenCV only.

This module must import without PyTorch (a phone or a server without it runs
``tools/infer_onnx.py``), so of zole it imports only the torch-free ``zole.io`` and
``zole.zoom``; it defines the graph contract that ``zole.onnx`` writes.

Graph contract of a deploy model (``tools/export_onnx.py``, default)::

    inputs   left, right   uint8   N x H x W x 3   BGR as cv2.imread gives (NHWC), any H x W
                                                   (dynamic axes; fixed with --height/--width)
    output   disparity     float32 N x H x W       POSITIVE left-view disparity, input pixels

    inside:  x 1/255 - mean, bilinear Resize (antialias, half_pixel) to ceil(H/64) 64 x
             ceil(W/64) 64, DispNetC, Resize of predict_flow1 back to H x W, x -(W / aW)

A ``--raw`` export is the bare network (``img0``, ``img1``: float32 N x 3 x aH x aW,
preprocessed; ``predict_flow1``: N x 1 x aH/2 x aW/2, Caffe's NEGATIVE disparity); this runtime
refuses it with a message that says so.

``metadata_props`` (``META_*`` keys): the graph kind, the model config (arch, width), the
per-channel mean (JSON, BGR, 0..1 units), the checkpoint provenance (JSON), the layout above
and the quantisation.

Images must be at least ``zole.io.MIN_INPUT_SIZE`` (64) pixels per side in ``predict`` (the
size DispNetC can see; ``run`` is the bare graph and takes any size). ``predict``'s zoom and
input resolution are ``zole.zoom.rescaled``, the operator of the PyTorch paths, resampling in
numpy as PyTorch does (antialiased when shrinking), so that ``tools/infer_onnx.py --zoom r`` and
``tools/evaluate.py --model M.onnx --zoom r`` give the same disparity. In folders, pairs are
matched by file name without extension; two images of one folder with the same name (``a.png``
and ``a.PNG``) are refused, not one of them silently dropped.

Disparity files (``write_disparity``): ``.pfm`` float32 (rows bottom-up, little-endian), ``.npy``
float32, ``.png`` 16-bit KITTI style: value = round(256 d), clipped to 1..65535 so that every
pixel reads back valid (0 is KITTI's "invalid"; negative predictions are stored as 1/256 px).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as ort_state

from zole.cli import UserError
from zole.io import (KITTI_DISPARITY_SCALE, MIN_INPUT_SIZE, check_input_size, colorize_disparity,
                     imwrite, read_image, read_pair, write_pfm as _write_pfm)
from zole.zoom import rescaled, seen_size

__all__ = [
    "DEPLOY_INPUTS", "DEPLOY_OUTPUT", "RAW_INPUTS", "RAW_OUTPUT", "GRAPH_DEPLOY", "GRAPH_RAW",
    "META_GRAPH", "META_ARCH", "META_WIDTH", "META_MEAN", "META_PROVENANCE", "META_LAYOUT",
    "META_QUANTIZATION", "CALIBRATION_SIZE", "DEPLOY_LAYOUT", "RAW_LAYOUT", "KITTI_DISPARITY_SCALE",
    "OnnxModelError", "StereoSession", "session_options", "read_image", "read_pair",
    "find_pairs", "write_disparity", "write_pfm", "write_kitti_png", "colorize_disparity",
    "write_colorized", "DISPARITY_WRITERS", "IMAGE_SUFFIXES", "MIN_INPUT_SIZE",
]

DEPLOY_INPUTS = ("left", "right")
DEPLOY_OUTPUT = "disparity"
RAW_INPUTS = ("img0", "img1")
RAW_OUTPUT = "predict_flow1"

GRAPH_DEPLOY, GRAPH_RAW = "deploy", "raw"
META_GRAPH = "zole.graph"
META_ARCH = "zole.arch"
META_WIDTH = "zole.width"
META_MEAN = "zole.mean"
META_PROVENANCE = "zole.provenance"
META_LAYOUT = "zole.layout"
META_QUANTIZATION = "zole.quantization"
# The key of the zole.quantization recipe (JSON) that holds [H, W] of the largest calibration
# pair: an int8 model's ranges cover the disparities of pairs of about that size.
CALIBRATION_SIZE = "calibration_size"

DEPLOY_LAYOUT = ("inputs left, right: uint8 N x H x W x 3 BGR (cv2.imread); output disparity: "
                 "float32 N x H x W, positive left-view disparity in input pixels")
RAW_LAYOUT = ("inputs img0, img1: float32 N x 3 x H x W, BGR x 1/255 - mean, H and W multiples "
              "of 64; output predict_flow1: float32 N x 1 x H/2 x W/2, negative disparity in "
              "input pixels (Caffe's sign)")

_UINT16_MAX = 65535
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")

# What onnxruntime raises for a file it cannot load as a model (bad protobuf, bad graph, an
# operator it lacks): all of them mean "not a usable model", a user error.
_LOAD_ERRORS = (ort_state.InvalidProtobuf, ort_state.InvalidGraph, ort_state.Fail,
                ort_state.InvalidArgument, ort_state.NoSuchFile, ort_state.NotImplemented,
                ort_state.RuntimeException)


class OnnxModelError(UserError):
    """A file that is not a zole deploy model onnxruntime can run."""


def session_options(threads: Optional[int] = None, profile: Optional[str] = None
                    ) -> ort.SessionOptions:
    """Options of every zole session: all graph optimisations, ``threads`` intra-op threads
    (None: onnxruntime's default, one per core), sequential execution (the net is a chain).
    ``profile``: path prefix of onnxruntime's per-operator JSON profile (None: no profiling)."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.inter_op_num_threads = 1
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise UserError(f"threads must be a positive integer, got {threads!r}")
        options.intra_op_num_threads = threads
    if profile is not None:
        options.enable_profiling = True
        options.profile_file_prefix = os.fspath(profile)
    options.log_severity_level = 3  # errors only: no optimiser chatter on the console
    return options


def _first_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0][:300] if lines else type(error).__name__


def _as_batch(image: np.ndarray) -> np.ndarray:
    """uint8 H x W x 3 -> float32 1 x 3 x H x W, the layout of ``zole.zoom`` predictors."""
    return image.transpose(2, 0, 1)[None].astype(np.float32)


def _check_image(image: np.ndarray, label: str) -> None:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{label} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{label} must be a uint8 H x W x 3 BGR image (as cv2.imread gives), "
                         f"got {image.dtype} with shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{label} is empty ({image.shape})")


class StereoSession:
    """An onnxruntime session of a zole deploy model (see the module docstring).

    ``path``: the ``.onnx`` file; ``threads``: intra-op threads (None = onnxruntime default);
    ``profile``: path prefix of onnxruntime's per-operator profile (``end_profiling`` writes it
    and returns its path).
    """

    def __init__(self, path, threads: Optional[int] = None, profile: Optional[str] = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"ONNX model not found: {self.path}")
        try:
            self.session = ort.InferenceSession(str(self.path), session_options(threads, profile),
                                                providers=["CPUExecutionProvider"])
        except _LOAD_ERRORS as error:
            raise OnnxModelError(f"{self.path}: not a loadable ONNX model "
                                 f"({_first_line(error)})") from None
        self.metadata: Dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        self._check_signature()

    def _check_signature(self) -> None:
        inputs = {item.name: item for item in self.session.get_inputs()}
        outputs = [item.name for item in self.session.get_outputs()]
        if set(inputs) == set(RAW_INPUTS):
            raise OnnxModelError(f"{self.path}: is a bare-network (--raw) export with inputs "
                                 f"{', '.join(RAW_INPUTS)}; inference needs the deploy pipeline "
                                 "(export without --raw)")
        wanted = f"inputs {', '.join(DEPLOY_INPUTS)} (uint8 N x H x W x 3) and output " \
                 f"{DEPLOY_OUTPUT}"
        if set(inputs) != set(DEPLOY_INPUTS) or outputs != [DEPLOY_OUTPUT]:
            raise OnnxModelError(f"{self.path}: has inputs {sorted(inputs)} and outputs "
                                 f"{outputs}; a zole deploy model has {wanted}")
        for name in DEPLOY_INPUTS:
            item = inputs[name]
            if item.type != "tensor(uint8)" or len(item.shape) != 4 or item.shape[3] != 3:
                raise OnnxModelError(f"{self.path}: input {name} is {item.type} of shape "
                                     f"{item.shape}; a zole deploy model has {wanted}")
        self.input_shape = inputs[DEPLOY_INPUTS[0]].shape  # ints where static, str where dynamic

    def _check_size(self, height: int, width: int) -> None:
        fixed_h, fixed_w = self.input_shape[1], self.input_shape[2]
        if (isinstance(fixed_h, int) and fixed_h != height) or (
                isinstance(fixed_w, int) and fixed_w != width):
            raise UserError(f"{self.path} was exported for {fixed_h} x {fixed_w} (H x W) images "
                             f"only (static shape), got {height} x {width}; export it without "
                             "--height/--width for any size")

    def _check_pair(self, left: np.ndarray, right: np.ndarray) -> None:
        _check_image(left, "left")
        _check_image(right, "right")
        if left.shape != right.shape:
            raise UserError(f"left {left.shape[1]}x{left.shape[0]} and right "
                             f"{right.shape[1]}x{right.shape[0]} (W x H) must have the same size")

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity H x W (float32, positive) of one uint8 H x W x 3 BGR pair."""
        self._check_pair(left, right)
        self._check_size(left.shape[0], left.shape[1])
        feed = {DEPLOY_INPUTS[0]: np.ascontiguousarray(left)[None],
                DEPLOY_INPUTS[1]: np.ascontiguousarray(right)[None]}
        return self.session.run([DEPLOY_OUTPUT], feed)[0][0]

    def _predict_batch(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The graph as a ``zole.zoom`` predictor: float N x 3 x H x W BGR 0..255 ->
        N x 1 x H x W, the images rounded to uint8 as the graph takes them (as
        ``zole.baselines.to_bgr_uint8`` rounds them for the PyTorch paths)."""
        def as_image(batch: np.ndarray) -> List[np.ndarray]:
            pixels = np.clip(np.rint(batch), 0, 255).astype(np.uint8)
            return list(pixels.transpose(0, 2, 3, 1))

        maps = [self.run(l, r) for l, r in zip(as_image(left), as_image(right))]
        return np.stack(maps)[:, None]

    def predictor(self, zoom: float = 1.0, resolution: Optional[Tuple[int, int]] = None
                  ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """``predict`` at ``zoom`` and ``resolution``, both checked here, once."""
        graph = self._predict_batch
        zoomed = rescaled(graph, zoom=zoom, resolution=resolution)
        if resolution is None:
            where = f"the images zoomed by {zoom:g}"
        else:
            where = f"the images at {resolution[1]}x{resolution[0]}" + (
                f" zoomed by {zoom:g}" if zoom != 1 else "")

        def predict(left: np.ndarray, right: np.ndarray) -> np.ndarray:
            self._check_pair(left, right)
            height, width = left.shape[:2]
            check_input_size(height, width)
            seen = seen_size(height, width, float(zoom), resolution)
            if seen != (height, width):
                check_input_size(*seen, where)
            if zoomed is graph:  # nothing to resample: the graph on the pair as it is
                return self.run(left, right)
            return zoomed(_as_batch(left), _as_batch(right))[0, 0]

        return predict

    def predict(self, left: np.ndarray, right: np.ndarray, zoom: float = 1.0,
                resolution: Optional[Tuple[int, int]] = None) -> np.ndarray:
        """Positive float32 disparity H x W of ``left``. ``zoom`` = r != 1 is test-time zoom
        (the paper's eq. 1: both views resized by r, run, the disparity resized back and
        divided by r) and ``resolution`` (H', W') feeds the pair at that size: both
        ``zole.zoom.rescaled``, antialiased bilinear resampling as in PyTorch. Both the pair
        and what the network gets must have ``MIN_INPUT_SIZE`` pixels per side
        (``UserError``)."""
        return self.predictor(zoom, resolution)(left, right)

    def end_profiling(self) -> str:
        """Stop profiling; the path of onnxruntime's JSON profile."""
        return self.session.end_profiling()

    @property
    def calibration_size(self) -> Optional[Tuple[int, int]]:
        """(H, W) of the largest pair an int8 model was calibrated on (None: a float model, or
        one quantised before the size was recorded)."""
        try:
            size = json.loads(self.metadata[META_QUANTIZATION])[CALIBRATION_SIZE]
            return int(size[0]), int(size[1])
        except (KeyError, TypeError, ValueError, IndexError):
            return None

    def config(self) -> Dict[str, object]:
        """arch, width, mean and provenance from the model's metadata_props (missing: absent)."""
        found: Dict[str, object] = {}
        for key, label in ((META_ARCH, "arch"), (META_GRAPH, "graph"),
                           (META_QUANTIZATION, "quantization")):
            if key in self.metadata:
                found[label] = self.metadata[key]
        for key, label in ((META_WIDTH, "width"), (META_MEAN, "mean"),
                           (META_PROVENANCE, "provenance")):
            if key in self.metadata:
                found[label] = json.loads(self.metadata[key])
        return found


# -- images and pairs -------------------------------------------------------------------------
def _unique(named: List[Tuple[str, Path]], where: str) -> Dict[str, Path]:
    """name -> path; two images with one name would pair (or write) only one: refused."""
    found: Dict[str, Path] = {}
    for name, path in named:
        if name in found:
            raise UserError(f"{where}: {found[name].name} and {path.name} have the same name "
                            f"{name!r} (pairs are matched by name without extension); keep one")
        found[name] = path
    return found


def _images(folder: Path) -> Dict[str, Path]:
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{folder} is a file, not an image folder")
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    return _unique([(path.stem, path) for path in sorted(folder.iterdir())
                    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES], str(folder))


def _match(lefts: Dict[str, Path], rights: Dict[str, Path], where: str
           ) -> List[Tuple[str, Path, Path]]:
    unmatched = sorted(set(lefts) ^ set(rights))
    if unmatched:
        shown = ", ".join(unmatched[:5]) + (" ..." if len(unmatched) > 5 else "")
        raise UserError(f"{where}: {len(unmatched)} image(s) without their other view: {shown}")
    if not lefts:
        raise UserError(f"{where}: no stereo pairs found (image extensions: "
                         f"{', '.join(IMAGE_SUFFIXES)})")
    return [(name, lefts[name], rights[name]) for name in sorted(lefts)]


def find_pairs(left_dir=None, right_dir=None, pairs_dir=None) -> List[Tuple[str, Path, Path]]:
    """``(name, left_path, right_path)`` of every pair, sorted by name.

    Either ``left_dir`` and ``right_dir`` (views paired by file name without extension), or
    ``pairs_dir`` holding ``left/`` and ``right/`` folders (the same), or files ``NAME_L.ext``
    and ``NAME_R.ext`` (pair ``NAME``; ``_l``/``_r`` too).
    """
    if pairs_dir is not None:
        if left_dir is not None or right_dir is not None:
            raise UserError("give either a pairs folder or left and right folders, not both")
        pairs_dir = Path(pairs_dir)
        if (pairs_dir / "left").is_dir() and (pairs_dir / "right").is_dir():
            return _match(_images(pairs_dir / "left"), _images(pairs_dir / "right"),
                          str(pairs_dir))
        images = _images(pairs_dir)
        where = f"{pairs_dir} (NAME_L / NAME_R files)"
        lefts = _unique([(stem[:-2], path) for stem, path in images.items()
                         if stem[-2:] in ("_L", "_l")], where)
        rights = _unique([(stem[:-2], path) for stem, path in images.items()
                          if stem[-2:] in ("_R", "_r")], where)
        return _match(lefts, rights, where)
    if left_dir is None or right_dir is None:
        raise UserError("folder mode needs both a left and a right folder (or a pairs folder)")
    return _match(_images(Path(left_dir)), _images(Path(right_dir)),
                  f"{left_dir} and {right_dir}")


# -- disparity files --------------------------------------------------------------------------
def _check_disparity(path: str, disp: np.ndarray) -> np.ndarray:
    disp = np.asarray(disp)
    if disp.ndim != 2 or not np.issubdtype(disp.dtype, np.floating):
        raise ValueError(f"{path}: disparity must be a float H x W array, got {disp.dtype} "
                         f"with shape {disp.shape}")
    return disp.astype(np.float32)


def write_pfm(path, disp: np.ndarray) -> None:
    """``Pf`` PFM, float32 little-endian (scale -1), rows bottom-up (``zole.io.write_pfm``)."""
    path = os.fspath(path)
    _write_pfm(path, _check_disparity(path, disp))


def write_kitti_png(path, disp: np.ndarray) -> None:
    """16-bit KITTI PNG: round(256 d) clipped to 1..65535 (see the module docstring)."""
    path = os.fspath(path)
    disp = _check_disparity(path, disp)
    if not np.isfinite(disp).all():
        raise ValueError(f"{path}: disparity holds NaN or inf; a KITTI PNG needs finite values")
    raw = np.clip(np.round(disp.astype(np.float64) * KITTI_DISPARITY_SCALE), 1, _UINT16_MAX)
    imwrite(path, raw.astype(np.uint16))


DISPARITY_WRITERS = {".pfm": write_pfm, ".png": write_kitti_png,
                     ".npy": lambda path, disp: np.save(path, _check_disparity(path, disp),
                                                        allow_pickle=False)}


def write_disparity(path, disp: np.ndarray) -> None:
    """Write H x W disparity as ``.pfm``, ``.png`` (16-bit KITTI) or ``.npy`` by extension."""
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in DISPARITY_WRITERS:
        raise UserError(f"{path}: unknown disparity format {suffix!r} (expected "
                         f"{', '.join(DISPARITY_WRITERS)})")
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: folder {folder} does not exist")
    DISPARITY_WRITERS[suffix](path, disp)


def write_colorized(path, disp: np.ndarray) -> None:
    """``colorize_disparity`` of ``disp`` written as an image (for people, not for reading)."""
    imwrite(os.fspath(path), colorize_disparity(disp))
