"""Which torch device a run uses: ``device: auto | cpu | cuda`` of its configuration, resolved."""
from __future__ import annotations

import torch

from softennet.errors import UserError


def resolve_device(name: str) -> torch.device:
    """The torch device for ``name``: ``auto`` is CUDA where available, else the CPU; ``cuda``
    where it is not available is a :class:`UserError`."""
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("device: 'cuda' requested but CUDA is not available on this machine")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)
