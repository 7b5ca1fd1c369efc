"""Disparity <-> depth: the network's sigmoid output mapped to z-depth in cm (Monodepth2's map)."""
from __future__ import annotations

import torch


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Sigmoid disparity d in [0, 1] -> depth (cm) = 1 / (1/max_depth + (1/min_depth - 1/max_depth) * d).

    d = 0 gives ``max_depth``, d = 1 gives ``min_depth`` (both in cm; a run's values are
    ``model.min_depth`` / ``model.max_depth`` of its configuration).

    Args:
        disp: (...) float disparity in [0, 1], any shape (the networks give (B, 1, H, W)).
        min_depth, max_depth: the depth range (cm), ``0 < min_depth < max_depth``.

    Returns:
        (...) depth in cm, the shape and dtype of ``disp``.

    Example:
        >>> disp_to_depth(torch.tensor([0.0, 1.0]), 0.1, 20.0).tolist()
        [20.0, 0.10000000149011612]
    """
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)
