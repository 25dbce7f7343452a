import signal
import time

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


@pytest.fixture(scope="session")
def no_training_extra(tmp_path_factory):
    """Environment variables of a runtime-only install (``pip install zole``): PYTHONPATH starts
    with fake packages for every module of the ``train`` extra (torch, onnx, ...) that raise
    ModuleNotFoundError, as an absent package does."""
    import os

    from zole.cli import TRAIN_EXTRA_MODULES

    fakes = tmp_path_factory.mktemp("no_training_extra")
    for name in TRAIN_EXTRA_MODULES:
        (fakes / name).mkdir()
        (fakes / name / "__init__.py").write_text(
            f"raise ModuleNotFoundError(\"No module named '{name}' (a runtime-only test "
            f"environment)\", name={name!r})\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(fakes)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def _tiny_args(checkpoint, out, *extra):
    return ["--checkpoint", checkpoint, "--out", str(out), "--image-size", "96", "128",
            "--crop", "64", "64", "--batch-size", "4", "--num-target", "6", "--num-synthetic", "6",
            "--num-val", "2", "--val-every", "2", "--threads", "1", "--device", "cpu", *extra]


@pytest.fixture
def tiny_args():
    """CLI arguments of a seconds-long Algorithm 1 run on the embedded domains (tests of
    tools/train_zole.py and of the reports on top of it)."""
    return _tiny_args


@pytest.fixture
def torch_generic_kernels():
    """PyTorch on two threads: then its CPU bilinear runs the generic kernel for images too
    (on one thread, 3-channel images take a channels-last kernel that sums the four corners in
    another order, a float rounding apart), the kernel whose sums ``zole.zoom`` reproduces."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(threads)


def _stop_with_sigterm(process, ready, timeout=240):
    """Wait until ``ready()`` while ``process`` runs, send it SIGTERM and return its
    ``(stdout, stderr)``; a process still running when this fails is killed."""
    try:
        began = time.monotonic()
        while not ready():
            assert process.poll() is None, process.communicate()[1][-2000:]
            assert time.monotonic() - began < timeout, "timed out"
            time.sleep(0.2)
        process.send_signal(signal.SIGTERM)
        return process.communicate(timeout=timeout)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


@pytest.fixture
def stop_with_sigterm():
    """``stop_with_sigterm(process, ready)``: the SIGTERM half of the tools' stop-and-resume
    tests."""
    return _stop_with_sigterm
