"""Checkpoints: our ``.pt`` format, and loading/saving every supported format by extension.

A zole checkpoint is a ``torch.save``d dict that ``torch.load(path, weights_only=True)`` reads
(it holds only tensors, str, int, float, bool, lists and dicts)::

    {"format": "zole-checkpoint", "format_version": 2,
     "config": {"arch": "DispNetC", "width": 1.0},      # zole.models.build_model(**config)
     "state_dict": {"conv1.weight": Tensor, ..., "mean": Tensor 2x3x1x1},
     "mean": [b, g, r],                                 # = state_dict["mean"][0], left image
     "mean_right": [b, g, r],                           # = state_dict["mean"][1], right image
     "metadata": {"source", "training", "zole_version", "created", ...}}

Means are in 0..1 units, BGR (Caffe's img0s_aug / img1s_aug blob 2). Version 1 (one mean, 1x3x1x1,
for both images; no "mean_right") is still read: ``read_checkpoint`` returns it in the version 2
layout, the one mean in both rows.

Weights that are not finite (NaN, inf: a diverged training, a damaged file) are refused when any
format is loaded (``load_any``), written (``save_any``) or exported, naming every such tensor.

``FORMATS`` maps file extensions to readers and writers (``.pt``, ``.caffemodel``,
``.caffemodel.h5`` / ``.h5``, ``.onnx``: ``zole.onnx``); ``load_any``/``save_any`` dispatch on
it and ``tools/convert_checkpoint.py`` is ``convert_checkpoint``. Another format is one more entry.
Every file is written atomically (``atomic_write``): a failed write leaves no partial file and
keeps whatever was at the path before.
"""
import hashlib
import os
import pickle
import secrets
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Callable, Dict, Mapping, Optional, Sequence, Tuple

import torch

from zole.caffe.caffemodel import encode_caffemodel, read_caffemodel
from zole.caffe.errors import BlobMismatchError, CaffeFormatError
from zole.caffe.hdf5 import read_caffe_hdf5, write_caffe_hdf5
from zole.caffe.mapping import (caffe_net_from_state_dict, format_shape, infer_config,
                                state_dict_from_caffe)
from zole.caffe.net import CaffeNet
from zole.models import build_model

CHECKPOINT_FORMAT = "zole-checkpoint"
CHECKPOINT_FORMAT_VERSION = 2
# Versions this zole reads: 1 had one mean (state_dict["mean"] 1x3x1x1) for both images.
_READABLE_VERSIONS = (1, 2)
# The pretrained model shipped with the package (written by the training issue).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "zole_dispnetc.pt"
_REQUIRED_KEYS = ("format", "format_version", "config", "state_dict", "mean", "metadata")
_MEAN_KEYS = ("mean", "mean_right")  # top-level copies of the rows of state_dict["mean"]
_UNSPECIFIED = "unspecified"


class CheckpointError(ValueError):
    """A file that is not a usable zole checkpoint, or an unsupported extension."""


class NonFiniteWeightsError(CheckpointError):
    """Weights with NaN or inf values: they would run and write all-NaN disparities."""


# What torch.load(weights_only=True) raised on 3000 truncated or bit-flipped checkpoints; any
# of them means "damaged file", never a bug of ours.
_UNREADABLE_PICKLE_ERRORS = (pickle.UnpicklingError, RuntimeError, EOFError, ValueError,
                             KeyError, IndexError, TypeError, AttributeError, OverflowError,
                             struct.error)
# Every error a user can cause with a bad path or file; the CLI turns them into one line.
# (All but OSError are ValueErrors, which zole.cli.run_cli prints as one line as well.)
USER_ERRORS = (CheckpointError, CaffeFormatError, BlobMismatchError, OSError)

StateDict = Dict[str, torch.Tensor]
Loaded = Tuple[StateDict, Dict[str, object], Dict[str, object]]


def check_finite(state_dict: Mapping[str, torch.Tensor], source) -> None:
    """Refuse NaN / inf values, naming every tensor that has them and how many."""
    bad = []
    for key, tensor in state_dict.items():
        if tensor.is_floating_point() and tensor.device.type != "meta":
            count = int(tensor.numel() - torch.isfinite(tensor).sum())
            if count:
                bad.append(f"{key} contains {count} NaN/inf values (of {tensor.numel()})")
    if bad:
        raise NonFiniteWeightsError(f"{source}: weights that are not finite: {'; '.join(bad)} "
                                    "(a diverged training or a damaged file?)")


# -- atomic writing --------------------------------------------------------------------------
def _check_directory(path: Path):
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")


@contextmanager
def atomic_write(path):
    """Yield a temporary path beside ``path``; on success it is fsynced and ``os.replace``d onto
    ``path``, on any failure it is removed and ``path`` is left as it was."""
    path = Path(path)
    _check_directory(path)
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


# -- the .pt format --------------------------------------------------------------------------
def _zole_version() -> str:
    try:
        return package_metadata.version("zole")
    except package_metadata.PackageNotFoundError:
        return "unknown (zole not installed)"


def _plain(value, where: str):
    """``value`` with tuples as lists and scalar subclasses (``numpy.float64``...) as the
    builtin types, checked to hold only what weights_only loading allows."""
    if value is None:
        return None
    for plain_type in (bool, int, float, str):
        if isinstance(value, plain_type):
            return plain_type(value)
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{where}[{index}]") for index, item in enumerate(value)]
    if isinstance(value, dict):
        for key in value:
            if not isinstance(key, str):
                raise TypeError(f"{where} has a non-str key {key!r}")
        return {key: _plain(item, f"{where}.{key}") for key, item in value.items()}
    raise TypeError(f"{where} is a {type(value).__name__}; checkpoint metadata may hold only "
                    "None, str, int, float, bool, lists and dicts")


def _checkpoint_dict(state_dict: Mapping[str, torch.Tensor], config: Mapping[str, object],
                     metadata: Optional[Mapping[str, object]]) -> dict:
    resolved = {"source": _UNSPECIFIED, "training": _UNSPECIFIED}
    resolved.update(_plain(dict(metadata or {}), "metadata"))
    resolved["zole_version"] = _zole_version()
    resolved["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    # clone: a tensor that views a larger storage would otherwise save all of it.
    tensors = {key: value.detach().to("cpu").clone(memory_format=torch.contiguous_format)
               for key, value in state_dict.items()}
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": {"arch": str(config["arch"]), "width": float(config["width"])},
        "state_dict": tensors,
        **dict(zip(_MEAN_KEYS, _mean_rows(tensors["mean"]))),
        "metadata": resolved,
    }


def _mean_rows(mean: torch.Tensor):
    """[left, right] as lists of 3 floats; a 3-value mean is both."""
    rows = [[float(value) for value in row] for row in mean.reshape(-1, 3).tolist()]
    return rows * 2 if len(rows) == 1 else rows


def _write_pt(path: Path, state_dict: StateDict, config, metadata, extra=None) -> None:
    contents = _checkpoint_dict(state_dict, config, metadata)
    for key, value in (extra or {}).items():
        if key in contents:
            raise ValueError(f"extra checkpoint key {key!r} would overwrite a zole checkpoint field")
        contents[key] = value
    with atomic_write(path) as temporary:
        torch.save(contents, temporary)


def save_checkpoint(path, model: torch.nn.Module, metadata: Optional[dict] = None,
                    extra: Optional[dict] = None) -> Path:
    """Write ``model`` (``arch``, ``width``, state_dict with ``mean``) as a zole checkpoint.

    ``metadata``: provenance, e.g. ``{"source": "FlyingThings3D + KITTI object",
    "training": "ZOLE, 10k iterations, lr 5e-5"}``; ``zole_version`` and ``created`` (UTC,
    ISO 8601) are added. Only str/int/float/bool/list/dict values are allowed.
    ``extra``: further top-level entries (tensors allowed, e.g. the training state of last.pt),
    ignored by the loaders.
    """
    path = Path(path)
    _write_pt(path, model.state_dict(), {"arch": model.arch, "width": model.width}, metadata,
              extra)
    return path


def _unreadable_reason(error: Exception) -> str:
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    detail = next((line for line in lines if "WeightsUnpickler error" in line),
                  lines[0] if lines else "")
    return f"{type(error).__name__}: {detail[:200]}" if detail else type(error).__name__


def read_checkpoint(path) -> dict:
    """The raw contents of a zole ``.pt`` checkpoint, checked to be complete and well typed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        contents = torch.load(path, map_location="cpu", weights_only=True)
    except _UNREADABLE_PICKLE_ERRORS as error:
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated, damaged "
                              f"or another kind of file; {_unreadable_reason(error)})") from None
    _check_contents(contents, path)
    if contents["format_version"] == 1:
        contents = _upgrade_from_version_1(contents)
    return contents


def _upgrade_from_version_1(contents: dict) -> dict:
    """Version 1's one mean (1x3x1x1) becomes the mean of both images (2x3x1x1)."""
    state_dict = dict(contents["state_dict"])
    if "mean" in state_dict:
        state_dict["mean"] = state_dict["mean"].reshape(1, 3, 1, 1).repeat(2, 1, 1, 1)
    return {**contents, "format_version": CHECKPOINT_FORMAT_VERSION, "state_dict": state_dict,
            "mean_right": list(contents["mean"])}


def _check_contents(contents, path: Path):
    if not isinstance(contents, dict):
        raise CheckpointError(f"{path}: holds a {type(contents).__name__}, not a zole "
                              "checkpoint dict")
    if contents.get("format") != CHECKPOINT_FORMAT:
        if contents and all(isinstance(value, torch.Tensor) for value in contents.values()):
            raise CheckpointError(f"{path}: is a bare state_dict, not a zole checkpoint (no "
                                  f"'format': '{CHECKPOINT_FORMAT}'); write it with "
                                  "zole.checkpoint.save_checkpoint")
        raise CheckpointError(f"{path}: not a zole checkpoint (format "
                              f"{contents.get('format')!r}, expected {CHECKPOINT_FORMAT!r})")
    version = contents.get("format_version")
    if isinstance(version, bool) or version not in _READABLE_VERSIONS:
        newer = isinstance(version, int) and version > CHECKPOINT_FORMAT_VERSION
        raise CheckpointError(f"{path}: format_version {version!r}"
                              + (" was written by a newer zole" if newer else " is invalid")
                              + "; this zole reads versions "
                              + ", ".join(map(str, _READABLE_VERSIONS)))
    required = _REQUIRED_KEYS + (("mean_right",) if version >= 2 else ())
    missing = [key for key in required if key not in contents]
    if missing:
        raise CheckpointError(f"{path}: zole checkpoint lacks {missing}")
    config, state_dict, mean = contents["config"], contents["state_dict"], contents["mean"]
    if (not isinstance(config, dict) or not isinstance(config.get("arch"), str)
            or isinstance(config.get("width"), bool)
            or not isinstance(config.get("width"), (int, float))):
        raise CheckpointError(f"{path}: config {config!r} needs a str 'arch' and a number "
                              "'width'")
    if not isinstance(state_dict, dict) or not all(
            isinstance(key, str) and isinstance(value, torch.Tensor)
            for key, value in state_dict.items()):
        raise CheckpointError(f"{path}: state_dict is not a dict of str -> Tensor")
    if not isinstance(contents["metadata"], dict):
        raise CheckpointError(f"{path}: metadata is a {type(contents['metadata']).__name__}, "
                              "not a dict")
    rows = [contents[key] for key in _MEAN_KEYS[:1 if version == 1 else 2]]
    for key, row in zip(_MEAN_KEYS, rows):
        if (not isinstance(row, list) or len(row) != 3
                or not all(isinstance(value, float) for value in row)):
            raise CheckpointError(f"{path}: {key} {row!r} is not a list of 3 floats")
    stored = state_dict.get("mean")
    # NaN equal to NaN here: a non-finite mean is refused as such by check_finite.
    if stored is not None and (stored.numel() != 3 * len(rows) or not torch.allclose(
            stored.reshape(-1, 3).double(), torch.tensor(rows, dtype=torch.float64), rtol=0.0,
            atol=0.0, equal_nan=True)):
        raise CheckpointError(f"{path}: {' and '.join(_MEAN_KEYS[:len(rows)])} {rows} disagree "
                              f"with state_dict['mean'] {stored.reshape(-1).tolist()}")


# -- model skeletons and state_dict checks ---------------------------------------------------
def _describe(config: Mapping[str, object]) -> str:
    return f"{config['arch']}(width={config['width']})"


def _skeleton(config: Mapping[str, object], source) -> torch.nn.Module:
    """The model of ``config`` on the meta device: shapes, names and layer types without
    allocating or initialising 38 M parameters."""
    try:
        with torch.device("meta"):
            return build_model(config["arch"], width=config["width"])
    except ValueError as error:
        raise CheckpointError(f"{source}: config {dict(config)} does not build a model "
                              f"({error})") from None


def _check_state_dict(state_dict: Mapping[str, torch.Tensor], model: torch.nn.Module,
                      source, target: str):
    """Refuse a state_dict whose keys or shapes differ from ``model``'s, naming all of them."""
    expected = model.state_dict()
    missing = [key for key in expected if key not in state_dict]
    extra = [key for key in state_dict if key not in expected]
    wrong = [f"{key}: {format_shape(state_dict[key].shape)} in the file, "
             f"{format_shape(expected[key].shape)} in the model"
             for key in expected if key in state_dict
             and tuple(state_dict[key].shape) != tuple(expected[key].shape)]
    wrong += [f"{key}: dtype {state_dict[key].dtype} in the file, {expected[key].dtype} in the "
              "model" for key in expected
              if key in state_dict and state_dict[key].dtype != expected[key].dtype]
    parts = [f"{len(items)} {label}: {', '.join(items)}"
             for label, items in (("missing", missing), ("extra", extra),
                                  ("mis-shaped or mis-typed", wrong)) if items]
    if parts:
        raise CheckpointError(f"{source}: state_dict does not match {target}: "
                              + " | ".join(parts))


# -- readers and writers by format -----------------------------------------------------------
def _load_pt(path: Path) -> Loaded:
    contents = read_checkpoint(path)
    config = contents["config"]
    _check_state_dict(contents["state_dict"], _skeleton(config, path), path, _describe(config))
    return contents["state_dict"], dict(config), contents["metadata"]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as source_file:
        for block in iter(lambda: source_file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _load_caffe_net(net: CaffeNet, path: Path, format_name: str, mean=None) -> Loaded:
    config = infer_config(net, source=str(path))
    model = _skeleton(config, path)
    expected = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    layer_types = {name: layer_type for name, layer_type, _ in model.caffe_layers()}
    state_dict = state_dict_from_caffe(net, expected, layer_types=layer_types,
                                       source=str(path), target=_describe(config), mean=mean)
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
    model = _skeleton(config, "state_dict")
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
    # Imported here: zole.onnx imports this module (and onnx is only needed for .onnx files).
    from zole.onnx.weights import read_onnx_weights
    state_dict, config, metadata = read_onnx_weights(path)
    _check_state_dict(state_dict, _skeleton(config, path), path, _describe(config))
    return state_dict, config, metadata


def _save_onnx(path: Path, state_dict: StateDict, config, metadata) -> None:
    """The full deploy pipeline with the defaults of tools/export_onnx.py."""
    from zole.onnx.export import export_onnx
    export_onnx(_model_with_weights(config, state_dict, path), path, metadata=metadata)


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
    CheckpointFormat("zole checkpoint", (".pt",), _load_pt, _write_pt),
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
    _check_state_dict(state_dict, _skeleton(config, path), "state_dict", _describe(config))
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
    _check_directory(destination)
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
    return _model_with_weights(config, state_dict, path).to(map_location).eval()


def _model_with_weights(config: Mapping[str, object], state_dict: StateDict,
                        source) -> torch.nn.Module:
    """``build_model(**config)`` holding ``state_dict`` (already checked against it).

    The skeleton takes the loaded tensors as they are (``assign=True``): no 38 M-parameter
    random initialisation that would be overwritten at once. A model with buffers outside its
    state_dict (computed in ``__init__``) is built and initialised normally instead.
    """
    model = _skeleton(config, source)
    if all(name in state_dict for name, _ in model.named_buffers()):
        model.load_state_dict(state_dict, assign=True)
        return model
    model = build_model(config["arch"], width=config["width"])
    model.load_state_dict(state_dict)
    return model
