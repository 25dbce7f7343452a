"""Data for Zoom and Learn: the sample contract, generators of both domains, real-dataset
readers, disparity/image I/O, the paper's augmentation and the mixed list of Algorithm 1.

Sample contract (``zole.data.sample``): ``dataset[i]`` is a dict with ``left``, ``right``
(uint8 H x W x 3 BGR), ``disp`` (float32 H x W positive left-view disparity, NaN invalid, or
None), ``name`` and ``domain`` (``"synthetic"`` / ``"target"``); :func:`collate_stereo` makes
batches of torch tensors.

=========================  ============================================================
``synthetic``              :class:`SyntheticStereo` (FlyingThings3D stand-in, ground truth)
``phone``                  :class:`PhoneStereo` (target domain, no ground truth),
                           :class:`PhoneCamera`; ``zole.data.phone.PhoneGroundTruth``
                           (hidden ground truth, evaluation only, not exported here)
``flyingthings3d``         :class:`FlyingThings3D` (+ FlyingThings3D-80), export writer
``kitti``                  :class:`KITTI2015`, :class:`KITTIObject`
``phone_folder``           :class:`PhoneFolder`
``middlebury``             :class:`Middlebury`
``crops``, ``augment``     :class:`RandomCrop`, :class:`CenterCrop`, :class:`SyntheticAugment`
``rescale``                :class:`Rescale` (every pair resized by one factor)
``mixed``                  :class:`MixedStereo` (the shuffled list of Algorithm 1)
``io``                     PFM, KITTI PNG, .npy, images, colourised disparity
=========================  ============================================================
"""
from .augment import SyntheticAugment
from .cache import InMemoryCache
from .collate import collate_stereo
from .crops import CenterCrop, RandomCrop
from .flyingthings3d import FlyingThings3D, export_flyingthings3d
from ..io import (colorize_disparity, read_disparity, read_image, read_kitti_disparity,
                 read_pair, read_pfm, write_disparity, write_disparity_png, write_image,
                 write_kitti_disparity, write_pfm)
from .kitti import KITTI2015, KITTIObject
from .middlebury import Middlebury
from .mixed import MixedStereo
from .phone import PhoneStereo
from .phone_camera import PhoneCamera
from .phone_folder import PhoneFolder
from .rescale import Rescale
from .sample import DOMAIN_SYNTHETIC, DOMAIN_TARGET, DOMAINS, make_sample
from .synthetic import SyntheticStereo, flyingthings3d_80_threshold

__all__ = [
    "CenterCrop", "DOMAINS", "InMemoryCache", "DOMAIN_SYNTHETIC", "DOMAIN_TARGET", "FlyingThings3D", "KITTI2015",
    "KITTIObject", "Middlebury", "MixedStereo", "PhoneCamera", "PhoneFolder",
    "PhoneStereo", "RandomCrop", "Rescale", "SyntheticAugment", "SyntheticStereo", "collate_stereo",
    "colorize_disparity", "export_flyingthings3d", "flyingthings3d_80_threshold", "make_sample",
    "read_disparity", "read_image", "read_kitti_disparity", "read_pair",
    "read_pfm", "write_disparity", "write_disparity_png", "write_image", "write_kitti_disparity",
    "write_pfm",
]
