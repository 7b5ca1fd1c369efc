"""Pathways between the depth and lumen decoders (paper section IV; docs/method.md#pathways).

At each configured decoder level (4 = coarsest, H/16 .. 0 = finest, H; see ``decoders.py``) both
decoders first compute that level's features, then each is refined with the OTHER decoder's features
of the same level (before either refinement) as guidance:

    depth' = layer_lumen_to_depth(depth, guidance = alpha * lumen)
    lumen' = layer_depth_to_lumen(lumen, guidance = alpha * depth)

Layers (x, g: (B, C, h, w), C = DECODER_CHANNELS[level]; output (B, C, h, w)):
- ``pac``  (TFG, SoftEnNet):  ReLU(PAC(x, alpha * g)), a 3x3 PAC with C -> C channels;
- ``conv`` (simple pathways): ReLU(conv3x3([x, alpha * g])), 2C -> C channels, zero padding;
- ``none``: no pathway modules at all (the baselines).
The kinds and their layer classes are registered in :data:`softennet.registry.PATHWAYS`.
PAC-alpha is one scalar buffer shared by every layer (saved in the state_dict, so a checkpoint keeps
the alpha it was trained with); change it with :meth:`CrossPathways.set_alpha`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from softennet.nets.decoders import DECODER_CHANNELS
from softennet.nets.pac import PacConv2d, pac_conv2d
from softennet.registry import PATHWAYS

DIRECTIONS = ("lumen_to_depth", "depth_to_lumen")


def tfg(x: torch.Tensor, guidance: torch.Tensor, alpha: torch.Tensor | float, weight: torch.Tensor,
        bias: torch.Tensor | None, kernel_size: int | None = None) -> torch.Tensor:
    """Task-specific feature guidance: ReLU(PAC(x, alpha * guidance)).

    Args:
        x: (B, C, H, W) float features of one task.
        guidance: (B, C_g, H, W) features of the other task.
        alpha: the guidance scale, a float or a () tensor.
        weight: (C_out, C, k, k); bias: (C_out,) or None; kernel_size: k (optional).

    Returns:
        (B, C_out, H, W) non-negative, the dtype of ``x``.

    Example:
        >>> tfg(torch.rand(1, 2, 4, 4), torch.rand(1, 3, 4, 4), 0.0, torch.rand(2, 2, 3, 3), None).shape
        torch.Size([1, 2, 4, 4])
    """
    return F.relu(pac_conv2d(x, alpha * guidance, weight, bias, kernel_size))


def simple_pathway(x: torch.Tensor, guidance: torch.Tensor, alpha: torch.Tensor | float,
                   weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The plain-convolution pathway: ReLU(conv3x3([x, alpha * guidance])) with zero padding.

    Args:
        x: (B, C, H, W) float features; guidance: (B, C_g, H, W).
        alpha: the guidance scale, a float or a () tensor.
        weight: (C_out, C + C_g, 3, 3); bias: (C_out,) or None.

    Returns:
        (B, C_out, H, W) non-negative, the dtype of ``x``.

    Example:
        >>> simple_pathway(torch.rand(1, 2, 4, 4), torch.rand(1, 3, 4, 4), 1.0, torch.rand(2, 5, 3, 3), None).shape
        torch.Size([1, 2, 4, 4])
    """
    return F.relu(F.conv2d(torch.cat([x, alpha * guidance], dim=1), weight, bias, padding=weight.shape[-1] // 2))


class TFGLayer(nn.Module):
    """ReLU(PAC(x, alpha * g)) with a 3x3 PAC of ``channels -> channels``."""

    def __init__(self, channels: int, kernel_size: int = 3):
        super().__init__()
        self.pac = PacConv2d(channels, channels, kernel_size)

    def forward(self, x: torch.Tensor, guidance: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
        return tfg(x, guidance, alpha, self.pac.weight, self.pac.bias, self.pac.kernel_size)


class SimplePathwayLayer(nn.Module):
    """ReLU(conv3x3([x, alpha * g])), ``2 * channels -> channels``."""

    def __init__(self, channels: int, kernel_size: int = 3):
        super().__init__()
        self.conv = nn.Conv2d(2 * channels, channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, guidance: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
        return simple_pathway(x, guidance, alpha, self.conv.weight, self.conv.bias)


class CrossPathways(nn.Module):
    """All pathway layers of one model. ``layers[f"{level}_{direction}"]`` exists for every configured
    level and direction. ``forward(level, depth, lumen) -> (depth', lumen')``; a level without
    pathways returns its inputs unchanged."""

    def __init__(self, kind: str, levels, directions=DIRECTIONS, channels=DECODER_CHANNELS,
                 alpha: float = 1.0):
        super().__init__()
        layer = PATHWAYS.load(kind, where="pathway")  # a RegistryError (a ValueError) lists the kinds
        bad = [d for d in directions if d not in DIRECTIONS]
        if bad:
            raise ValueError(f"pathway_directions: expected items of {DIRECTIONS}, got {bad}")
        self.kind = kind
        self.levels = tuple(sorted(set(int(lvl) for lvl in levels), reverse=True))
        self.directions = tuple(d for d in DIRECTIONS if d in directions)
        self.layers = nn.ModuleDict({
            f"{lvl}_{d}": layer(channels[lvl]) for lvl in self.levels for d in self.directions})
        self.register_buffer("alpha", torch.tensor(float(alpha)))

    def set_alpha(self, alpha: float) -> None:
        alpha = float(alpha)
        if not alpha >= 0:
            raise ValueError(f"PAC-alpha must be >= 0, got {alpha}")
        self.alpha.fill_(alpha)

    def forward(self, level: int, depth: torch.Tensor, lumen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        new_depth, new_lumen = depth, lumen
        key = f"{level}_lumen_to_depth"
        if key in self.layers:
            new_depth = self.layers[key](depth, lumen, self.alpha)
        key = f"{level}_depth_to_lumen"
        if key in self.layers:
            new_lumen = self.layers[key](lumen, depth, self.alpha)
        return new_depth, new_lumen
