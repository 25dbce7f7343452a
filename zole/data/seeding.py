"""Random streams derived from ``(purpose, seed, index, epoch, ...)``, never from global state.

Every random choice in ``zole.data`` (scene layout, textures, camera degradations, crops,
augmentation, the shuffled list of Algorithm 1) draws from a ``numpy.random.Generator`` built
here from a ``numpy.random.SeedSequence`` whose entropy is the tuple of integers that identify
the draw. Pair ``i`` of epoch ``e`` is therefore the same whether it is produced alone, in a
loop, or in any DataLoader worker, and two purposes (say a crop and an augmentation that share
a user seed) never share a stream because the purpose's name is part of the entropy.
"""
import zlib

import numpy as np


def purpose_key(purpose: str) -> int:
    """Stable 32-bit integer for a purpose name (CRC-32; Python's ``hash`` is salted per run)."""
    if not isinstance(purpose, str) or not purpose:
        raise ValueError(f"purpose must be a non-empty string, got {purpose!r}")
    return zlib.crc32(purpose.encode("utf-8"))


def seed_sequence(purpose: str, *keys: int) -> np.random.SeedSequence:
    """``SeedSequence`` with entropy ``(purpose_key(purpose), *keys)``.

    ``keys`` are non-negative integers such as the user seed, a split code, the sample index
    and the epoch; SeedSequence refuses negative entropy, so we check here with a clear message.
    """
    entropy = [purpose_key(purpose)]
    for key in keys:
        if isinstance(key, (bool, np.bool_)) or not isinstance(key, (int, np.integer)):
            raise ValueError(f"random-stream keys must be integers, got {key!r} for {purpose!r}")
        if key < 0:
            raise ValueError(f"random-stream keys must be >= 0, got {key} for {purpose!r}")
        entropy.append(int(key))
    return np.random.SeedSequence(entropy)


def derive_rng(purpose: str, *keys: int) -> np.random.Generator:
    """``numpy.random.Generator`` for one draw, see :func:`seed_sequence`."""
    return np.random.default_rng(seed_sequence(purpose, *keys))
