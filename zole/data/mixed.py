"""``MixedStereo``: the list of Algorithm 1 that mixes target pairs and synthetic pairs.

Algorithm 1 of the paper: "Shuffle the training data to form a list l", then for each batch
"draw an index i from list l": i <= N_dom is a target-domain pair (no ground truth; the
trainer computes the zoomed pseudo ground truth D_i and the graph Laplacians), i > N_dom a
synthetic pair with its ground truth. With the phone experiment's 1900 target and 8000
synthetic pairs (Sec. 5.1) the list is 1900 / 9900 = 0.19 target. Two ways to build it:

``target_fraction=None`` (``--batch-mix list``): the literal list. Epoch e is a permutation of
    the N_dom + N_syn pairs drawn from (seed, e), every pair once per epoch; the target share
    is N_dom / (N_dom + N_syn), so it equals the paper's only with pools in its proportion.
``target_fraction=F`` (``--batch-mix fraction``, the training default): the paper's share
    whatever the pool sizes. F is taken as the nearest fraction p/q with q <= 1000 (0.19 =
    19/100, 1900/9900 = 19/99, exactly); epoch e is a block of L slots, L the smallest multiple
    of q from 100 on (198 for 19/99), whose K = L p/q target slots are placed by a permutation
    drawn from (seed, e). So every block holds exactly K target pairs - the share over any run
    is F to within one block's rounding - and, inside a block, a batch's count is random as in
    the paper's shuffled list (batch 4, F = 19/99: 0 target pairs in 42% of the batches, 1 in
    41%, 2 in 14%, 3 or 4 in 2%; mean 4F = 0.77; batch 6: 1.15). The t-th target slot of the run takes pair
    perm_e'(t mod N_dom) with e' = t // N_dom and perm_e' a permutation drawn from (seed, e'),
    so each target pair appears once per pass over the target pool, and likewise the
    synthetic pairs; the wrapped dataset's epoch (fresh crops, augmentation) is that pass.

MixedStereo is a plain map-style dataset whose position k holds list entry l[k]. Iterate it IN
ORDER (DataLoader ``shuffle=False``; for several processes a ``DistributedSampler(dataset,
shuffle=False)``, which deals consecutive runs of the same list to the ranks) and call
:meth:`set_epoch` each epoch. Each sample is marked by its role, whatever the wrapped dataset
said: target -> ``domain="target"``, ``disp=None`` (ground truth never reaches the trainer);
synthetic -> ``domain="synthetic"``, disparity required.
"""
import math
from fractions import Fraction
from typing import Optional, Tuple

import numpy as np
from torch.utils.data import Dataset

from .sample import DOMAIN_SYNTHETIC, DOMAIN_TARGET, without_ground_truth
from .seeding import derive_rng

# Fewest slots of a fraction block: many batches (25 of 4), so that a batch's target count
# varies as in a shuffled list instead of following a fixed pattern.
MIN_BLOCK = 100
# Largest denominator of the fraction F is rounded to (the share is exact to 1/1000 or better).
MAX_DENOMINATOR = 1000


def fraction_block(target_fraction: float) -> Tuple[int, int]:
    """(L, K): a block of L list slots holds exactly K target pairs, K / L = ``target_fraction``
    rounded to the nearest fraction with a denominator <= 1000."""
    if isinstance(target_fraction, bool) or not isinstance(target_fraction, (int, float)) or not (
            0 < target_fraction < 1):
        raise ValueError(f"target_fraction must be a number with 0 < F < 1, got {target_fraction!r}")
    share = Fraction(target_fraction).limit_denominator(MAX_DENOMINATOR)
    if not 0 < share < 1:
        raise ValueError(f"target_fraction {target_fraction} rounds to {share} with denominators "
                         f"<= {MAX_DENOMINATOR}; use 1/{MAX_DENOMINATOR} <= F <= 1 - 1/{MAX_DENOMINATOR}")
    repeat = math.ceil(MIN_BLOCK / share.denominator)
    return share.denominator * repeat, share.numerator * repeat


class MixedStereo(Dataset):
    def __init__(self, target_dataset, synthetic_dataset, seed: int = 0,
                 target_fraction: Optional[float] = None):
        self.target = target_dataset
        self.synthetic = synthetic_dataset
        self.num_target = len(target_dataset)
        self.num_synthetic = len(synthetic_dataset)
        self.seed = seed
        self.target_fraction = target_fraction
        self.block = None if target_fraction is None else fraction_block(target_fraction)
        if self.block is not None and not (self.num_target and self.num_synthetic):
            raise ValueError(f"target_fraction {target_fraction} needs target and synthetic pairs, "
                             f"got {self.num_target} and {self.num_synthetic}")
        self._pool_epoch = {}  # id(pool) -> the epoch last set on it
        self.epoch = 0
        self._order, self._pool_epochs = self._draw(0)

    def _pool_order(self, purpose: str, count: int, first: int, draws: int) -> Tuple[np.ndarray, np.ndarray]:
        """(pool indices, pool epochs) of the draws first, ..., first + draws - 1 of a pool of
        ``count`` pairs visited pass after pass, each pass in its own permutation."""
        t = np.arange(first, first + draws)
        passes = t // count
        indices = np.empty(draws, dtype=np.int64)
        for p in np.unique(passes):
            here = passes == p
            indices[here] = derive_rng(purpose, self.seed, int(p)).permutation(count)[t[here] % count]
        return indices, passes

    def _draw(self, epoch: int) -> Tuple[np.ndarray, np.ndarray]:
        """The list of ``epoch`` (entry < num_target: target pair, else synthetic pair
        entry - num_target) and the epoch of the wrapped dataset for each entry."""
        if self.block is None:
            order = derive_rng("mixed-order", self.seed, epoch).permutation(self.num_target + self.num_synthetic)
            return order, np.full(len(order), epoch, dtype=np.int64)
        length, targets = self.block
        is_target = np.zeros(length, dtype=bool)
        is_target[derive_rng("mixed-roles", self.seed, epoch).permutation(length)[:targets]] = True
        order = np.empty(length, dtype=np.int64)
        passes = np.empty(length, dtype=np.int64)
        index, passes[is_target] = self._pool_order("mixed-target-order", self.num_target,
                                                    epoch * targets, targets)
        order[is_target] = index
        index, passes[~is_target] = self._pool_order("mixed-synthetic-order", self.num_synthetic,
                                                     epoch * (length - targets), length - targets)
        order[~is_target] = self.num_target + index
        return order, passes

    def set_epoch(self, epoch: int) -> None:
        """The list of ``epoch``; in list mode also the epoch of both wrapped datasets (in
        fraction mode each sample sets its pool's pass)."""
        if not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be an int >= 0, got {epoch!r}")
        self.epoch = epoch
        self._order, self._pool_epochs = self._draw(epoch)
        if self.block is None:
            for dataset in (self.target, self.synthetic):
                self._set_pool_epoch(dataset, epoch)

    def _set_pool_epoch(self, dataset, epoch: int) -> None:
        inner = getattr(dataset, "set_epoch", None)
        if callable(inner) and self._pool_epoch.get(id(dataset)) != epoch:
            inner(epoch)
            self._pool_epoch[id(dataset)] = epoch

    @property
    def order(self) -> np.ndarray:
        """The list l of this epoch: entry < num_target = target pair, else synthetic pair
        (entry - num_target)."""
        return self._order.copy()

    @property
    def is_target(self) -> np.ndarray:
        """Which positions of this epoch's list are target pairs."""
        return self._order < self.num_target

    def __len__(self):
        return len(self._order)

    def __getitem__(self, position: int) -> dict:
        if not 0 <= position < len(self):
            raise IndexError(f"position {position} out of range for {len(self)} mixed pairs")
        entry = int(self._order[position])
        pool_epoch = int(self._pool_epochs[position])
        if entry < self.num_target:
            self._set_pool_epoch(self.target, pool_epoch)
            return without_ground_truth(self.target[entry], DOMAIN_TARGET)
        self._set_pool_epoch(self.synthetic, pool_epoch)
        sample = dict(self.synthetic[entry - self.num_target])
        if sample["disp"] is None:
            raise ValueError(f"{sample['name']}: a synthetic-role pair needs ground truth, got "
                             f"disp=None (hide_ground_truth on a source-domain reader?)")
        sample["domain"] = DOMAIN_SYNTHETIC
        return sample
