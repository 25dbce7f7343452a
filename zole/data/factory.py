"""Datasets by name, so every tool can feed any reader into any role.

``make_dataset(kind, split, root=None, ...)`` returns a dataset of the sample contract;
``make_ground_truth(kind, dataset)`` returns an indexable of the evaluation ground truth
(None where the dataset has none). The embedded domains need no root.
"""
from __future__ import annotations

from typing import Optional, Tuple

from .flyingthings3d import FlyingThings3D
from .kitti import KITTI2015, KITTIObject
from .middlebury import Middlebury
from .phone import PhoneGroundTruth, PhoneStereo
from .phone_folder import PhoneFolder
from .sample import DOMAIN_SYNTHETIC, DOMAIN_TARGET
from .synthetic import SyntheticStereo

KINDS = ("synthetic", "synthetic-80", "phone", "flyingthings3d", "flyingthings3d-80",
         "kitti2015", "kitti-object", "middlebury", "folder")
EMBEDDED = ("synthetic", "synthetic-80", "phone")

# FlyingThings3D and the embedded synthetic domain have TRAIN / TEST; the phone domain has
# train / val / test; the real target datasets are one folder each (their split is the root).
_FT3D_SPLIT = {"train": "TRAIN", "val": "TEST", "test": "TEST"}
_SYNTHETIC_SPLIT = {"train": "train", "val": "test", "test": "test"}


class _View:
    """Passes a wrapped dataset through (length, epochs, samples); subclasses change one thing."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def set_epoch(self, epoch):
        inner = getattr(self.dataset, "set_epoch", None)
        if callable(inner):
            inner(epoch)

    def __getitem__(self, index):
        return self.dataset[index]


class _Renamed(_View):
    """The samples with ``domain`` forced (any reader can feed either role)."""

    def __init__(self, dataset, domain):
        super().__init__(dataset)
        self.domain = domain

    def __getitem__(self, index):
        sample = dict(self.dataset[index])
        sample["domain"] = self.domain
        return sample


def make_dataset(kind: str, split: str = "train", root: Optional[str] = None,
                 num_pairs: Optional[int] = None, size: Tuple[int, int] = (320, 320),
                 seed: int = 0, domain: Optional[str] = None, hide_ground_truth: bool = False):
    """A dataset of ``kind`` (see ``KINDS``) for ``split`` in train / val / test.

    ``size`` (H, W) and ``num_pairs`` apply to the embedded domains; ``root`` is required for
    the real datasets. ``domain`` overrides the role the samples are marked with.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown dataset {kind!r}; choose one of {', '.join(KINDS)}")
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    if kind not in EMBEDDED and root is None:
        raise ValueError(f"dataset {kind!r} needs a root folder")
    height, width = size
    if kind in ("synthetic", "synthetic-80"):
        count = num_pairs if num_pairs is not None else (2000 if split == "train" else 64)
        dataset = SyntheticStereo(count, height, width, seed=seed, split=_SYNTHETIC_SPLIT[split],
                                  max_disparity_filter="ft3d80" if kind == "synthetic-80" else None)
        if hide_ground_truth:
            dataset = _Hidden(dataset)
    elif kind == "phone":
        dataset = PhoneStereo(split, num_pairs=num_pairs, height=height, width=width, seed=seed)
    elif kind in ("flyingthings3d", "flyingthings3d-80"):
        dataset = FlyingThings3D(root, split=_FT3D_SPLIT[split], prepare_80=kind.endswith("-80"),
                                 hide_ground_truth=hide_ground_truth)
    elif kind == "kitti2015":
        dataset = KITTI2015(root, prepare=True, hide_ground_truth=hide_ground_truth)
    elif kind == "kitti-object":
        dataset = KITTIObject(root, prepare=True)
    elif kind == "middlebury":
        dataset = Middlebury(root, hide_ground_truth=hide_ground_truth)
    else:
        dataset = PhoneFolder(root, hide_ground_truth=hide_ground_truth)
    if num_pairs is not None and kind not in EMBEDDED and num_pairs < len(dataset):
        dataset = _Subset(dataset, num_pairs)
    if domain is not None:
        dataset = _Renamed(dataset, domain)
    return dataset


class _Hidden(_Renamed):
    """Target-domain samples whose ground truth is withheld."""

    def __init__(self, dataset):
        super().__init__(dataset, DOMAIN_TARGET)

    def __getitem__(self, index):
        sample = super().__getitem__(index)
        sample["disp"] = None
        return sample


class _Subset(_View):
    """The first ``count`` samples."""

    def __init__(self, dataset, count):
        super().__init__(dataset)
        self.count = count

    def __len__(self):
        return self.count

    def __getitem__(self, index):
        if not 0 <= index < self.count:
            raise IndexError(index)
        return self.dataset[index]


def make_ground_truth(kind: str, dataset, split: str = "test", num_pairs: Optional[int] = None,
                      size: Tuple[int, int] = (320, 320), seed: int = 0):
    """Evaluation ground truth for ``dataset`` made by ``make_dataset`` with the same options:
    the hidden phone ground truth, or the readers' own ``disp``; None if there is none."""
    if kind == "phone":
        return PhoneGroundTruth(split, num_pairs=num_pairs, height=size[0], width=size[1], seed=seed)
    if kind == "kitti-object":
        return None
    return _OwnDisparity(dataset)


class _OwnDisparity(_View):
    def __getitem__(self, index):
        return self.dataset[index]["disp"]


def evaluation_data(kind: str, split: str = "test", root: Optional[str] = None,
                    num_pairs: Optional[int] = None, size: Tuple[int, int] = (320, 320),
                    seed: int = 0):
    """``(dataset, ground_truth)`` to evaluate on: ``make_dataset`` with the phone domain's
    hidden ground truth from ``make_ground_truth``; the readers carry theirs in the samples
    (ground_truth None, which ``evaluate`` reads as "use the samples' disp")."""
    dataset = make_dataset(kind, split, root, num_pairs, size, seed)
    if len(dataset) == 0:
        raise ValueError(f"dataset {kind!r} ({split}{', ' + root if root else ''}) has no pairs")
    ground_truth = None
    if kind == "phone":  # the only kind whose samples hide a ground truth that exists
        ground_truth = make_ground_truth(kind, dataset, split, num_pairs, size, seed)
    return dataset, ground_truth


__all__ = ["KINDS", "EMBEDDED", "make_dataset", "make_ground_truth", "evaluation_data", "DOMAIN_SYNTHETIC"]
