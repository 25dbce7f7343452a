"""``DatasetWrapper``: base of the datasets that transform another dataset's samples."""
from torch.utils.data import Dataset


class DatasetWrapper(Dataset):
    """Wraps ``dataset``; :meth:`set_epoch` sets the epoch here and in every wrapped dataset
    that has one, so ``RandomCrop(SyntheticAugment(ds)).set_epoch(e)`` reaches both.

    The epoch must be set in the main process before a DataLoader iteration starts: workers
    get a copy of the dataset when they start (so not with ``persistent_workers=True``).
    """

    def __init__(self, dataset):
        self.dataset = dataset
        self.epoch = 0

    def __len__(self):
        return len(self.dataset)

    def set_epoch(self, epoch: int) -> None:
        if not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be an int >= 0, got {epoch!r}")
        self.epoch = epoch
        inner = getattr(self.dataset, "set_epoch", None)
        if callable(inner):
            inner(epoch)
