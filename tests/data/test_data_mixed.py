"""collate_stereo and MixedStereo (the list of Algorithm 1: shuffled, or with a fixed target share)."""
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from zole.data import MixedStereo, collate_stereo, make_sample
from zole.data.mixed import fraction_block


class Tagged(Dataset):
    """Tiny pairs named PREFIX/i; ``with_disp`` decides whether they carry ground truth."""

    def __init__(self, prefix, count, with_disp, domain, height=4, width=6):
        self.prefix, self.count, self.with_disp, self.domain = prefix, count, with_disp, domain
        self.height, self.width = height, width
        self.epoch = None

    def __len__(self):
        return self.count

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __getitem__(self, index):
        image = np.full((self.height, self.width, 3), index, np.uint8)
        disp = None
        if self.with_disp:
            disp = np.full((self.height, self.width), index + 0.25, np.float32)
        return make_sample(image, image, disp, f"{self.prefix}/{index}", self.domain)


def test_collate_stereo_blobs():
    samples = [Tagged("s", 2, True, "synthetic")[1], Tagged("t", 2, False, "target")[0]]
    batch = collate_stereo(samples)
    assert batch["left"].shape == batch["right"].shape == (2, 3, 4, 6)
    assert batch["left"].dtype == torch.float32 and batch["left"][0].eq(1.0).all()
    assert batch["disp"].shape == (2, 1, 4, 6)
    assert batch["disp"][0].eq(1.25).all() and batch["disp"][1].isnan().all()
    assert batch["has_disp"].tolist() == [True, False]
    assert batch["is_synthetic"].tolist() == [True, False]
    assert batch["names"] == ["s/1", "t/0"]
    # BGR channel order and 0..255 scale are kept
    image = np.zeros((4, 6, 3), np.uint8)
    image[..., 0] = 200
    one = collate_stereo([make_sample(image, image, None, "x", "target")])
    assert one["left"][0, 0].eq(200).all() and one["left"][0, 1:].eq(0).all()
    with pytest.raises(ValueError, match=r"s/0 is 4x6.*t/0 is 5x6"):
        collate_stereo([Tagged("s", 1, True, "synthetic")[0],
                        Tagged("t", 1, True, "target", height=5)[0]])
    with pytest.raises(ValueError, match="empty"):
        collate_stereo([])


def test_mixed_marks_roles_and_holds_each_pair_once_per_epoch():
    # the target reader has ground truth and says "synthetic": its role still wins
    target = Tagged("t", 5, True, "synthetic")
    synthetic = Tagged("s", 7, True, "target")
    mixed = MixedStereo(target, synthetic, seed=3)
    orders = []
    for epoch in range(3):
        mixed.set_epoch(epoch)
        assert target.epoch == synthetic.epoch == epoch
        samples = [mixed[k] for k in range(len(mixed))]
        names = [s["name"] for s in samples]
        assert sorted(names) == sorted([f"t/{i}" for i in range(5)] + [f"s/{i}" for i in range(7)])
        for sample in samples:
            if sample["name"].startswith("t/"):
                assert sample["domain"] == "target" and sample["disp"] is None
            else:
                assert sample["domain"] == "synthetic" and sample["disp"] is not None
        orders.append(names)
    assert orders[0] != orders[1] != orders[2]  # reshuffled every epoch
    assert orders[0][:5] != [f"t/{i}" for i in range(5)]  # shuffled, not concatenated
    again = MixedStereo(target, synthetic, seed=3)
    again.set_epoch(1)
    assert [again[k]["name"] for k in range(12)] == orders[1]
    other = MixedStereo(target, synthetic, seed=4)
    assert [other[k]["name"] for k in range(12)] != orders[0]
    assert sorted(mixed.order.tolist()) == list(range(12))


def test_mixed_batches_and_distributed_sampler():
    mixed = MixedStereo(Tagged("t", 6, False, "target"), Tagged("s", 6, True, "synthetic"), 0)
    batches = list(DataLoader(mixed, batch_size=4, shuffle=False, collate_fn=collate_stereo))
    assert len(batches) == 3
    assert any(b["is_synthetic"].any() and (~b["is_synthetic"]).any() for b in batches)
    for batch in batches:
        assert torch.equal(batch["has_disp"], batch["is_synthetic"])
    seen = []
    for rank in range(2):
        sampler = DistributedSampler(mixed, num_replicas=2, rank=rank, shuffle=False)
        sampler.set_epoch(0)
        loader = DataLoader(mixed, batch_size=3, sampler=sampler, collate_fn=collate_stereo)
        seen += [name for batch in loader for name in batch["names"]]
    assert sorted(seen) == sorted(mixed[k]["name"] for k in range(12))  # each once


def test_synthetic_role_needs_ground_truth():
    mixed = MixedStereo(Tagged("t", 1, False, "target"), Tagged("s", 1, False, "synthetic"), 0)
    position = int(np.nonzero(mixed.order == 1)[0][0])
    with pytest.raises(ValueError, match="s/0.*needs ground truth"):
        mixed[position]
    with pytest.raises(IndexError):
        mixed[2]


@pytest.mark.parametrize("fraction, block", [(0.19, (100, 19)), (1900 / 9900, (198, 38)),
                                             (0.5, (100, 50)), (1 / 3, (102, 34)),
                                             (0.0123, (813, 10))])
def test_fraction_block_is_exact(fraction, block):
    assert fraction_block(fraction) == block
    length, targets = block
    assert abs(targets / length - fraction) < 1 / (1000 * length)  # the best p/q, q <= 1000


@pytest.mark.parametrize("bad", [0, 1, -0.1, 1.5, 0.0001, True, "0.2"])
def test_fraction_block_refuses_shares_outside_the_open_interval(bad):
    with pytest.raises(ValueError, match="target_fraction"):
        fraction_block(bad)


def _roles(mixed, epochs):
    out = []
    for epoch in range(epochs):
        mixed.set_epoch(epoch)
        out.append(mixed.is_target.copy())
    return np.concatenate(out)


def test_fraction_mode_holds_the_share_in_every_block_whatever_the_pool_sizes():
    # 5 target and 7 synthetic pairs, but every block of 100 slots is 19 target
    mixed = MixedStereo(Tagged("t", 5, False, "target"), Tagged("s", 7, True, "synthetic"), seed=1,
                        target_fraction=0.19)
    assert len(mixed) == 100
    roles = _roles(mixed, 6)
    assert [int(block.sum()) for block in roles.reshape(6, 100)] == [19] * 6
    per_batch = roles.reshape(-1, 4).sum(axis=1)  # a batch's count varies as in a shuffled list
    assert set(per_batch.tolist()) >= {0, 1, 2}
    assert roles[:100].tolist() != roles[100:200].tolist()  # fresh placement per block
    again = MixedStereo(Tagged("t", 5, False, "target"), Tagged("s", 7, True, "synthetic"), seed=1,
                        target_fraction=0.19)
    assert np.array_equal(_roles(again, 6), roles)
    other = MixedStereo(Tagged("t", 5, False, "target"), Tagged("s", 7, True, "synthetic"), seed=2,
                        target_fraction=0.19)
    assert not np.array_equal(_roles(other, 6), roles)
    half = MixedStereo(Tagged("t", 5, False, "target"), Tagged("s", 7, True, "synthetic"), seed=1,
                       target_fraction=0.5)
    assert _roles(half, 6).mean() == 0.5


def test_fraction_mode_visits_each_pool_pair_once_per_pass_with_that_pass_as_epoch():
    target, synthetic = Tagged("t", 7, False, "target"), Tagged("s", 11, True, "synthetic")
    mixed = MixedStereo(target, synthetic, seed=0, target_fraction=0.25)
    seen = {"t": [], "s": []}
    for epoch in range(3):  # 75 target and 225 synthetic draws
        mixed.set_epoch(epoch)
        for position in range(len(mixed)):
            sample = mixed[position]
            prefix, index = sample["name"].split("/")
            pool = target if prefix == "t" else synthetic
            seen[prefix].append((pool.epoch, int(index)))
            assert (sample["disp"] is None) == (prefix == "t")
            assert sample["domain"] == ("target" if prefix == "t" else "synthetic")
    for prefix, count in (("t", 7), ("s", 11)):
        draws = seen[prefix]
        for start in range(0, len(draws) - count + 1, count):
            chunk = draws[start:start + count]
            assert {epoch for epoch, _ in chunk} == {start // count}  # the pool's pass
            assert sorted(index for _, index in chunk) == list(range(count))  # each pair once
    assert [index for _, index in seen["t"][:7]] != list(range(7))  # shuffled


def test_fraction_mode_needs_both_pools():
    with pytest.raises(ValueError, match="needs target and synthetic pairs"):
        MixedStereo(Tagged("t", 0, False, "target"), Tagged("s", 3, True, "synthetic"), 0,
                    target_fraction=0.19)
