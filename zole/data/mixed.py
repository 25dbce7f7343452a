"""``MixedStereo``: the shuffled list of Algorithm 1 (target pairs and synthetic pairs).

Algorithm 1 of the paper: "Shuffle the training data to form a list l", then for each batch
"draw an index i from list l": i <= N_dom is a target-domain pair (no ground truth; the
trainer computes the zoomed pseudo ground truth D_i and the graph Laplacians), i > N_dom a
synthetic pair with its ground truth.

MixedStereo is a plain map-style dataset whose position k holds list entry l[k]; the list is a
permutation of the N_dom + N_syn pairs drawn from (seed, epoch), so every pair appears exactly
once per epoch. Iterate it IN ORDER (DataLoader ``shuffle=False``; for several processes a
``DistributedSampler(dataset, shuffle=False)``, which deals consecutive runs of the same list
to the ranks) and call :meth:`set_epoch` each epoch for a new shuffle. Each sample is marked
by its role, whatever the wrapped dataset said: target -> ``domain="target"``, ``disp=None``
(ground truth never reaches the trainer); synthetic -> ``domain="synthetic"``, disparity
required.
"""
import numpy as np
from torch.utils.data import Dataset

from .sample import DOMAIN_SYNTHETIC, DOMAIN_TARGET, without_ground_truth
from .seeding import derive_rng


class MixedStereo(Dataset):
    def __init__(self, target_dataset, synthetic_dataset, seed: int = 0):
        self.target = target_dataset
        self.synthetic = synthetic_dataset
        self.num_target = len(target_dataset)
        self.num_synthetic = len(synthetic_dataset)
        self.seed = seed
        self.epoch = 0
        self._order = self._shuffle(0)

    def _shuffle(self, epoch):
        rng = derive_rng("mixed-order", self.seed, epoch)
        return rng.permutation(self.num_target + self.num_synthetic)

    def set_epoch(self, epoch: int) -> None:
        """New shuffled list for ``epoch``; also sets the epoch of both wrapped datasets."""
        if not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be an int >= 0, got {epoch!r}")
        self.epoch = epoch
        self._order = self._shuffle(epoch)
        for dataset in (self.target, self.synthetic):
            inner = getattr(dataset, "set_epoch", None)
            if callable(inner):
                inner(epoch)

    @property
    def order(self) -> np.ndarray:
        """The list l of this epoch: entry < num_target = target pair, else synthetic pair
        (entry - num_target)."""
        return self._order.copy()

    def __len__(self):
        return self.num_target + self.num_synthetic

    def __getitem__(self, position: int) -> dict:
        if not 0 <= position < len(self):
            raise IndexError(f"position {position} out of range for {len(self)} mixed pairs")
        entry = int(self._order[position])
        if entry < self.num_target:
            return without_ground_truth(self.target[entry], DOMAIN_TARGET)
        sample = dict(self.synthetic[entry - self.num_target])
        if sample["disp"] is None:
            raise ValueError(f"{sample['name']}: a synthetic-role pair needs ground truth, got "
                             f"disp=None (hide_ground_truth on a source-domain reader?)")
        sample["domain"] = DOMAIN_SYNTHETIC
        return sample
