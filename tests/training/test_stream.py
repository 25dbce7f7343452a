"""BatchStream's workers: the same batches as without them, in order or not, and a run trained
with them is the run trained without."""
import argparse

import torch

from zole.checkpoint import read_checkpoint
from zole.training import zole_train
from zole.training.stream import BatchStream


def _run(argv):
    parser = argparse.ArgumentParser()
    zole_train.add_arguments(parser)
    return zole_train.resolve_run(parser.parse_args(argv))


def _same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if torch.is_tensor(a[key]):
            assert torch.equal(a[key], b[key]) if a[key].dtype == torch.bool else \
                torch.equal(torch.nan_to_num(a[key], nan=-1e9), torch.nan_to_num(b[key], nan=-1e9)), key
        else:
            assert a[key] == b[key], key


def test_workers_make_the_batches_the_training_process_would(tiny_checkpoint, tiny_args, tmp_path):
    run = _run(tiny_args(tiny_checkpoint, tmp_path))
    train, shuffle, _ = zole_train._datasets(run)
    here = BatchStream(train, 4, 0, shuffle=shuffle)
    train, shuffle, _ = zole_train._datasets(run)
    ahead = BatchStream(train, 4, 0, shuffle=shuffle, workers=2, end=8)
    # in order (the loop; 6 + 6 pairs, so the batches run over epochs), then asked out of
    # order (a resume) and to the end, where the workers stop
    for iteration in [0, 1, 2, 3, 4, 5, 3, 6, 7]:
        _same(ahead.batch(iteration), here.make_batch(iteration))
    assert ahead._ahead is None
    _same(ahead.batch(2), here.make_batch(2))  # asked again after the end: started anew
    ahead.close()
    assert ahead._ahead is None


def test_a_run_with_workers_is_the_run_without(tiny_checkpoint, tiny_args, tmp_path):
    weights = {}
    for workers in (0, 2):
        out = tmp_path / f"workers{workers}"
        zole_train.train_zole(_run(tiny_args(tiny_checkpoint, out, "--iterations", "3",
                                             "--workers", str(workers))),
                              argv=["test"], progress=False)
        weights[workers] = read_checkpoint(out / "last.pt")["state_dict"]
    for name, value in weights[0].items():
        assert torch.equal(value, weights[2][name]), name
