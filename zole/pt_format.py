"""The zole checkpoint file (``.pt``), and the checks every weights format shares.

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

Shared by every format (``zole.checkpoint``'s registry, ``zole.onnx``): ``CheckpointError``,
``check_finite`` (weights that are not finite, NaN or inf, are refused when any format is read,
written or exported, naming every such tensor), ``skeleton`` / ``check_state_dict`` (a
state_dict against the model its config builds) and ``model_with_weights``.

The bottom of the weights modules: it imports neither the registry (``zole.checkpoint``) nor
``zole.onnx``; they import it.
"""
import pickle
import struct
from datetime import datetime, timezone
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Dict, Mapping, Optional, Tuple

import torch

from zole.caffe.mapping import format_shape
from zole.io import atomic_write
from zole.models import build_model

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_FORMAT_VERSION", "CheckpointError",
           "NonFiniteWeightsError", "StateDict", "Loaded", "check_finite", "save_checkpoint",
           "read_checkpoint", "load_pt", "write_pt", "describe", "skeleton", "check_state_dict",
           "model_with_weights"]

CHECKPOINT_FORMAT = "zole-checkpoint"
CHECKPOINT_FORMAT_VERSION = 2
# Versions this zole reads: 1 had one mean (state_dict["mean"] 1x3x1x1) for both images.
_READABLE_VERSIONS = (1, 2)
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


def write_pt(path: Path, state_dict: StateDict, config, metadata, extra=None) -> None:
    """Write ``state_dict`` of the ``config`` model as a ``.pt`` file (atomically)."""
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
    write_pt(path, model.state_dict(), {"arch": model.arch, "width": model.width}, metadata,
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
    config, state_dict = contents["config"], contents["state_dict"]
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
def describe(config: Mapping[str, object]) -> str:
    """``DispNetC(width=1.0)``: the model of a config, in messages."""
    return f"{config['arch']}(width={config['width']})"


def skeleton(config: Mapping[str, object], source) -> torch.nn.Module:
    """The model of ``config`` on the meta device: shapes, names and layer types without
    allocating or initialising 38 M parameters."""
    try:
        with torch.device("meta"):
            return build_model(config["arch"], width=config["width"])
    except ValueError as error:
        raise CheckpointError(f"{source}: config {dict(config)} does not build a model "
                              f"({error})") from None


def check_state_dict(state_dict: Mapping[str, torch.Tensor], model: torch.nn.Module,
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


def load_pt(path: Path) -> Loaded:
    """``(state_dict, config, metadata)`` of a ``.pt`` file, checked against its model."""
    contents = read_checkpoint(path)
    config = contents["config"]
    check_state_dict(contents["state_dict"], skeleton(config, path), path, describe(config))
    return contents["state_dict"], dict(config), contents["metadata"]


def model_with_weights(config: Mapping[str, object], state_dict: StateDict,
                       source) -> torch.nn.Module:
    """``build_model(**config)`` holding ``state_dict`` (already checked against it).

    The skeleton takes the loaded tensors as they are (``assign=True``): no 38 M-parameter
    random initialisation that would be overwritten at once. A model with buffers outside its
    state_dict (computed in ``__init__``) is built and initialised normally instead.
    """
    model = skeleton(config, source)
    if all(name in state_dict for name, _ in model.named_buffers()):
        model.load_state_dict(state_dict, assign=True)
        return model
    model = build_model(config["arch"], width=config["width"])
    model.load_state_dict(state_dict)
    return model
