"""``SyntheticAugment``: the paper's augmentation of synthetic pairs (Sec. 5.1).

"For each individual view in a synthetic pair, Gaussian noise (sigma in {0, 10, 15}) are
randomly added. The brightness of each image channel are also randomly adjusted (by a factor
of rho in {0.8, 1, 1.2})." Each view draws its own sigma and its own three channel factors
(uniformly among the listed values), so the two views of a pair differ photometrically, as
real pairs do. Brightness is applied first and noise after it, so sigma is the noise level
of the result in 0..255 units; the result is rounded and clipped to uint8. Geometry and
disparity are untouched. Random crops are a separate wrapper: ``RandomCrop(SyntheticAugment(ds,
seed), size, seed)``.
"""
import numpy as np

from .seeding import derive_rng
from .wrapper import DatasetWrapper

PAPER_NOISE_SIGMAS = (0.0, 10.0, 15.0)
PAPER_BRIGHTNESS_FACTORS = (0.8, 1.0, 1.2)


def augment_view(image: np.ndarray, rng: np.random.Generator, noise_sigmas=PAPER_NOISE_SIGMAS,
                 brightness_factors=PAPER_BRIGHTNESS_FACTORS) -> np.ndarray:
    """One view: per-channel brightness factors, then Gaussian noise, uint8 out."""
    sigma = float(rng.choice(noise_sigmas))
    factors = rng.choice(np.asarray(brightness_factors, dtype=np.float32), size=3)
    out = image.astype(np.float32) * factors
    if sigma > 0:
        out += np.float32(sigma) * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class SyntheticAugment(DatasetWrapper):
    """Augments both views of every sample of ``dataset`` independently; reproducible from
    (seed, index, epoch). Wrap the synthetic dataset with it before mixing domains."""

    def __init__(self, dataset, seed: int = 0, noise_sigmas=PAPER_NOISE_SIGMAS,
                 brightness_factors=PAPER_BRIGHTNESS_FACTORS):
        super().__init__(dataset)
        if not noise_sigmas or min(noise_sigmas) < 0:
            raise ValueError(f"noise_sigmas must be non-empty and >= 0, got {noise_sigmas!r}")
        if not brightness_factors or min(brightness_factors) <= 0:
            raise ValueError(f"brightness_factors must be non-empty and > 0, "
                             f"got {brightness_factors!r}")
        self.seed = seed
        self.noise_sigmas = tuple(float(s) for s in noise_sigmas)
        self.brightness_factors = tuple(float(f) for f in brightness_factors)

    def __getitem__(self, index: int) -> dict:
        sample = dict(self.dataset[index])
        rng_left, rng_right = derive_rng("synthetic-augment", self.seed, index,
                                         self.epoch).spawn(2)
        sample["left"] = augment_view(sample["left"], rng_left, self.noise_sigmas,
                                      self.brightness_factors)
        sample["right"] = augment_view(sample["right"], rng_right, self.noise_sigmas,
                                       self.brightness_factors)
        return sample
