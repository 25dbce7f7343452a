"""Checkpoints in every supported format, by extension: the format registry, and the
shipped model.

``FORMATS`` maps file extensions to readers and writers: ``.pt`` (the zole checkpoint,
``zole.pt_format``), ``.caffemodel`` and ``.caffemodel.h5`` / ``.h5`` (``zole.caffe``),
``.onnx`` (``zole.onnx``); ``load_any``/``save_any`` dispatch on it, ``load_checkpoint`` gives
a ready model, ``convert_checkpoint`` is ``tools/convert_checkpoint.py`` and
``export_checkpoint`` is ``tools/export_onnx.py``. Another format is one more entry.
Weights that are not finite (NaN, inf: a diverged training, a damaged file) are refused when any
format is loaded (``load_any``), written (``save_any``) or exported, naming every such tensor.
Every file is written atomically (``zole.io.atomic_write``): a failed write leaves no partial
file and keeps whatever was at the path before.

The registry is above the formats: ``zole.pt_format`` and ``zole.onnx`` never import it (a
test checks the direction). ``zole.onnx`` is imported when an ``.onnx`` file is read or
written, not with this module: onnx and onnxruntime add a second to every tool's start.
The names of the ``.pt`` format (``save_checkpoint``, ``read_checkpoint``, ``CheckpointError``,
...) and ``atomic_write`` are importable from here as well.
"""
import hashlib
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence, Tuple

import torch

from zole.caffe.caffemodel import encode_caffemodel, read_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.hdf5 import read_caffe_hdf5, write_caffe_hdf5
from zole.caffe.mapping import caffe_net_from_state_dict, infer_config, state_dict_from_caffe
from zole.caffe.net import CaffeNet
from zole.io import atomic_write, check_parent_folder
from zole.models import build_model
from zole.pt_format import (CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_VERSION, CheckpointError,
                            Loaded, NonFiniteWeightsError, StateDict, check_finite,
                            check_state_dict, describe, load_pt, model_with_weights,
                            read_checkpoint, save_checkpoint, skeleton, write_pt)

__all__ = ["DEFAULT_CHECKPOINT", "USER_ERRORS", "CheckpointFormat", "FORMATS", "format_of",
           "load_any", "save_any", "convert_checkpoint", "load_checkpoint", "export_checkpoint",
           # the .pt format and atomic writing, for the callers that import them from here
           "CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "CheckpointError",
           "NonFiniteWeightsError", "check_finite", "read_checkpoint", "save_checkpoint",
           "atomic_write"]

# The pretrained model shipped with the package (written by the training issue).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "zole_dispnetc.pt"
# Every error a user can cause with a bad path or file; the CLI turns them into one line.
# (All but OSError are ValueErrors, which zole.cli.run_cli prints as one line as well.)
USER_ERRORS = (CheckpointError, CaffeFormatError, BlobMismatchError, OSError)
# The quantisations of export_checkpoint (tools/export_onnx.py --quantize).
QUANTIZATIONS = ("int8",)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as source_file:
        for block in iter(lambda: source_file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _load_caffe_net(net: CaffeNet, path: Path, format_name: str, mean=None) -> Loaded:
    config = infer_config(net, source=str(path))
    model = skeleton(config, path)
    expected = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    layer_types = {name: layer_type for name, layer_type, _ in model.caffe_layers()}
    state_dict = state_dict_from_caffe(net, expected, layer_types=layer_types,
                                       source=str(path), target=describe(config), mean=mean)
    digest = _sha256(path)
    metadata = {
        "source": path.name,
        "source_format": format_name,
        "source_sha256": digest,
        "training": "unknown: Caffe weights, converted by zole",
    }
    if net.name:
        metadata["caffe_net_name"] = net.name
    if mean is not None:
        metadata["mean_given"] = [float(value) for value in mean]  # --mean: not in the file
    return state_dict, config, metadata


def _load_caffemodel(path: Path, mean=None) -> Loaded:
    return _load_caffe_net(read_caffemodel(path), path, "caffemodel", mean)


def _load_caffe_hdf5(path: Path, mean=None) -> Loaded:
    return _load_caffe_net(read_caffe_hdf5(path), path, "caffemodel.h5", mean)


def _caffe_net(state_dict: StateDict, config) -> CaffeNet:
    model = skeleton(config, "state_dict")
    layers = [(name, layer_type) for name, layer_type, _ in model.caffe_layers()]
    return caffe_net_from_state_dict(state_dict, layers, name=str(config["arch"]))


def _save_caffemodel(path: Path, state_dict: StateDict, config, metadata) -> None:
    data = encode_caffemodel(_caffe_net(state_dict, config))
    with atomic_write(path) as temporary:
        temporary.write_bytes(data)


def _save_caffe_hdf5(path: Path, state_dict: StateDict, config, metadata) -> None:
    net = _caffe_net(state_dict, config)
    with atomic_write(path) as temporary:
        write_caffe_hdf5(temporary, net)


def _load_onnx(path: Path) -> Loaded:
    # Imported here, one way (zole.onnx never imports this module): see the module docstring.
    from zole.onnx.weights import read_onnx_weights

    state_dict, config, metadata = read_onnx_weights(path)
    check_state_dict(state_dict, skeleton(config, path), path, describe(config))
    return state_dict, config, metadata


def _save_onnx(path: Path, state_dict: StateDict, config, metadata) -> None:
    """The full deploy pipeline with the defaults of tools/export_onnx.py."""
    from zole.onnx.export import export_onnx

    export_onnx(model_with_weights(config, state_dict, path), path, metadata=metadata)


@dataclass(frozen=True)
class CheckpointFormat:
    """One file format: the extensions that select it, and its reader and writer (None where
    the format is read-only or write-only). ``read(path, mean)``: ``mean`` (B, G, R) is taken
    only by formats that may lack one (``takes_mean``: Caffe nets without DataAugmentation)."""

    name: str
    suffixes: Tuple[str, ...]
    read: Optional[Callable[..., Loaded]]
    write: Optional[Callable[[Path, StateDict, dict, dict], None]]
    takes_mean: bool = False


FORMATS = (
    CheckpointFormat("zole checkpoint", (".pt",), load_pt, write_pt),
    CheckpointFormat("binary Caffe model", (".caffemodel",), _load_caffemodel, _save_caffemodel,
                     takes_mean=True),
    CheckpointFormat("Caffe HDF5 model", (".caffemodel.h5", ".h5"), _load_caffe_hdf5,
                     _save_caffe_hdf5, takes_mean=True),
    CheckpointFormat("ONNX deploy model", (".onnx",), _load_onnx, _save_onnx),
)


def format_of(path) -> CheckpointFormat:
    """The format whose longest suffix ends ``path``'s name (case-insensitive)."""
    name = Path(path).name.lower()
    matches = [(len(suffix), fmt) for fmt in FORMATS for suffix in fmt.suffixes
               if name.endswith(suffix)]
    if not matches:
        known = ", ".join(suffix for fmt in FORMATS for suffix in fmt.suffixes)
        raise CheckpointError(f"{path}: unknown checkpoint extension (known: {known})")
    return max(matches, key=lambda match: match[0])[1]


def load_any(path, mean: Optional[Sequence[float]] = None) -> Loaded:
    """``(state_dict, config, metadata)`` of a checkpoint in any format of ``FORMATS``, checked
    against ``build_model(**config)`` and to be finite. For Caffe files the config is inferred
    from the blobs; ``mean`` (B, G, R in 0..1, both images) is the mean of a Caffe net that has
    no DataAugmentation layer (a legacy V1 net), and is refused for any other file."""
    path = Path(path)
    fmt = format_of(path)
    if fmt.read is None:
        raise CheckpointError(f"{path}: {fmt.name} files can be written, not read")
    if mean is not None and not fmt.takes_mean:
        raise CheckpointError(f"{path}: --mean is for Caffe models without a DataAugmentation "
                              f"mean; a {fmt.name} carries its own")
    state_dict, config, metadata = fmt.read(path, mean) if mean is not None else fmt.read(path)
    check_finite(state_dict, path)
    return state_dict, config, metadata


def save_any(path, state_dict: StateDict, config: Mapping[str, object],
             metadata: Optional[Mapping[str, object]] = None) -> Path:
    """Write ``state_dict`` of the ``config`` model in the format ``path``'s extension names
    (Caffe formats keep no metadata)."""
    path = Path(path)
    fmt = format_of(path)
    if fmt.write is None:
        raise CheckpointError(f"{path}: {fmt.name} files can be read, not written")
    check_state_dict(state_dict, skeleton(config, path), "state_dict", describe(config))
    check_finite(state_dict, f"state_dict for {path}")
    fmt.write(path, state_dict, dict(config), dict(metadata or {}))
    return path


def convert_checkpoint(source, destination, mean: Optional[Sequence[float]] = None) -> Path:
    """Convert between any two formats of ``FORMATS``, chosen by extension. The destination is
    checked first, so that a typo fails before a long read. ``mean``: see ``load_any``."""
    destination = Path(destination)
    destination_format = format_of(destination)
    if destination_format.write is None:
        raise CheckpointError(f"{destination}: {destination_format.name} files can be read, "
                              "not written")
    check_parent_folder(destination)
    state_dict, config, metadata = load_any(source, mean)
    return save_any(destination, state_dict, config, metadata)


def load_checkpoint(path=None, map_location="cpu",
                    mean: Optional[Sequence[float]] = None) -> torch.nn.Module:
    """A ready model in eval mode from a checkpoint in any format of ``FORMATS``; with no
    ``path``, the pretrained model shipped at ``DEFAULT_CHECKPOINT``. ``map_location``: the
    device the model ends on. ``mean``: see ``load_any``."""
    if path is None:
        path = DEFAULT_CHECKPOINT
        if not path.is_file():
            raise FileNotFoundError(
                f"no shipped checkpoint exists yet: {path} is written by the training of the "
                "model; pass the path of a .pt, .caffemodel or .caffemodel.h5 checkpoint")
    state_dict, config, _ = load_any(path, mean)
    return model_with_weights(config, state_dict, path).to(map_location).eval()


def export_checkpoint(output, checkpoint=None, raw: bool = False, opset: Optional[int] = None,
                      size: Optional[Tuple[int, int]] = None, quantize: Optional[str] = None,
                      calibration_pairs: Optional[int] = None, calibration_dir=None,
                      float_layers: Optional[Sequence[str]] = None) -> Path:
    """``tools/export_onnx.py``: the checkpoint (default ``DEFAULT_CHECKPOINT``, any format of
    ``FORMATS``) exported to ``output`` by ``zole.onnx.export.export_onnx`` (``opset`` None:
    its ``DEFAULT_OPSET``); ``quantize="int8"`` adds static QDQ quantisation calibrated on the
    first ``calibration_pairs`` pairs (None: ``DEFAULT_CALIBRATION_PAIRS``) of the folder
    ``calibration_dir`` (``zole.data.PhoneFolder`` layouts), or of PhoneStereo("train") when
    it is None, rendered at ``size`` for a static-shape export (the int8 ranges of the
    flow-carrying layers follow the disparities, which grow with the image: docs/int8.md).
    ``float_layers``: the layers kept float32 besides predict_flow1 (None: the recipe's
    ``DEFAULT_FLOAT_LAYERS``; empty: every other layer int8, a few percent faster for some
    accuracy on wide disparities: docs/int8.md)."""
    from zole.onnx.export import (DEFAULT_CALIBRATION_PAIRS, DEFAULT_FLOAT_LAYERS, DEFAULT_OPSET,
                                  QUANTIZATION_NONE, export_onnx)

    output = Path(output)
    if output.suffix.lower() != ".onnx":
        raise ValueError(f"{output}: the output of an ONNX export must end in .onnx")
    if quantize not in (None, QUANTIZATION_NONE, *QUANTIZATIONS):
        raise ValueError(f"quantize must be 'int8' or None, got {quantize!r}")
    if float_layers is not None and quantize in (None, QUANTIZATION_NONE):
        raise ValueError("float layers choose what an int8 export keeps float32; add "
                         "--quantize int8")
    opset = DEFAULT_OPSET if opset is None else opset
    checkpoint = DEFAULT_CHECKPOINT if checkpoint is None else Path(checkpoint)
    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint not found: {checkpoint}"
                                + (" (the shipped model is written by the training; pass "
                                   "--checkpoint)" if checkpoint == DEFAULT_CHECKPOINT else ""))
    state_dict, config, provenance = load_any(checkpoint)
    model = build_model(config["arch"], width=config["width"])
    model.load_state_dict(state_dict)
    provenance = {**provenance, "exported_from": Path(checkpoint).name}
    if quantize in (None, QUANTIZATION_NONE):
        return export_onnx(model, output, raw=raw, opset=opset, size=size, metadata=provenance)
    if calibration_dir is not None and not Path(calibration_dir).is_dir():
        raise FileNotFoundError(f"calibration folder not found: {calibration_dir}")
    if raw:
        raise ValueError("int8 quantisation takes the deploy pipeline (its preprocessing and "
                         "resizing stay float); drop --raw")
    # Imported here: onnxruntime.quantization pulls in sympy (seconds of import time).
    from zole.onnx.quantize import quantize_int8

    with tempfile.TemporaryDirectory(prefix="zole_onnx_") as folder:
        float_model = export_onnx(model, Path(folder) / "float32.onnx", opset=opset, size=size,
                                  metadata=provenance, fold_weights=True)
        return quantize_int8(float_model, output, calibration_pairs=(
            DEFAULT_CALIBRATION_PAIRS if calibration_pairs is None else calibration_pairs),
            calibration_dir=calibration_dir,
            float_layers=DEFAULT_FLOAT_LAYERS if float_layers is None else tuple(float_layers),
            **({} if size is None or calibration_dir is not None
               else {"height": size[0], "width": size[1]}))
