"""The ``--device`` flag of every tool (training, evaluation, scale diversity, the premise
checks): a name -> a ``torch.device`` that exists on this machine."""
from __future__ import annotations

import torch

from zole.cli import UserError

__all__ = ["resolve_device"]


def resolve_device(name: str) -> torch.device:
    """--device: auto (CUDA where there is one), cpu, cuda or cuda:N; UserError otherwise."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise UserError(f"--device {name}: not a device; give auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"--device {name}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UserError(f"--device {name}: this machine has {torch.cuda.device_count()} "
                            f"CUDA device(s)")
    elif device.type != "cpu":
        raise UserError(f"--device {name}: not supported; give auto, cpu, cuda or cuda:N")
    return device
