import pytest
import torch

from zole.checkpoint import save_checkpoint
from zole.models import build_model


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A small DispNetC (width 0.125) standing in for the shipped model."""
    torch.manual_seed(0)
    model = build_model("DispNetC", 0.125)
    model.mean.fill_(0.4)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, model, {"source": "test", "training": "random init"})
    return str(path)


def _tiny_args(checkpoint, out, *extra):
    return ["--checkpoint", checkpoint, "--out", str(out), "--image-size", "96", "128",
            "--crop", "64", "64", "--batch-size", "4", "--num-target", "6", "--num-synthetic", "6",
            "--num-val", "2", "--val-every", "2", "--threads", "1", "--device", "cpu", *extra]


@pytest.fixture
def tiny_args():
    """CLI arguments of a seconds-long Algorithm 1 run on the embedded domains."""
    return _tiny_args
