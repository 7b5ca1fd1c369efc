"""Monodepth2-style U-Net decoders (depth: 4 sigmoid disparity heads; lumen: 2-class logits).

Level indexing (used by the pathways too): level ``i`` in 4 (coarsest) .. 0 (finest). Level ``i``
takes the previous level's output (level 4: the encoder's last feature), applies conv3x3 + ELU,
upsamples x2 (nearest), concatenates the encoder skip ``features[i - 1]`` (none at level 0), then
conv3x3 + ELU. Its output has ``DECODER_CHANNELS[i]`` channels at H / 2^i:

    level:     4      3     2     1    0
    channels:  256    128   64    32   16
    size:      H/16   H/8   H/4   H/2  H

The decoders are stepped one level at a time (:meth:`UNetDecoder.step`) so that two of them can run
in lockstep with pathways between them; :meth:`UNetDecoder.head` maps a level's output to a
prediction. Convolutions use replicate padding: Monodepth2 reflects, but reflection needs at least
2 pixels and a 32-pixel-high input gives a 1-pixel coarsest map; replication also keeps zeros away
from the borders.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from softennet.nets.encoder import ENCODER_CHANNELS

DECODER_CHANNELS = (16, 32, 64, 128, 256)
LEVELS = (4, 3, 2, 1, 0)  # decoding order, coarse to fine


def conv3x3(in_channels: int, out_channels: int) -> nn.Conv2d:
    """The decoders' 3x3 convolution, replicate-padded (Monodepth2's ``Conv3x3``).

    Args:
        in_channels, out_channels: C_in, C_out.

    Returns:
        an ``nn.Conv2d`` mapping (B, C_in, H, W) to (B, C_out, H, W) (float32 weight (C_out, C_in, 3, 3)).

    Example:
        >>> conv3x3(2, 4)(torch.rand(1, 2, 5, 5)).shape
        torch.Size([1, 4, 5, 5])
    """
    return nn.Conv2d(in_channels, out_channels, 3, padding=1, padding_mode="replicate")


class ConvBlock(nn.Module):
    """conv3x3 (replicate padding) + ELU: (B, in, H, W) -> (B, out, H, W)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class UNetDecoder(nn.Module):
    """The shared U-Net layout. ``step(level, x, features)`` computes one level; ``forward`` runs all
    levels and returns every level's output ``{level: (B, DECODER_CHANNELS[level], H/2^level, W/2^level)}``."""

    def __init__(self, num_ch_enc=ENCODER_CHANNELS, num_ch_dec=DECODER_CHANNELS):
        super().__init__()
        self.num_ch_enc = tuple(num_ch_enc)
        self.num_ch_dec = tuple(num_ch_dec)
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index i is level i
            c_in = self.num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            self.upconv0.append(ConvBlock(c_in, self.num_ch_dec[i]))
            c_in = self.num_ch_dec[i] + (self.num_ch_enc[i - 1] if i > 0 else 0)
            self.upconv1.append(ConvBlock(c_in, self.num_ch_dec[i]))

    def step(self, level: int, x: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
        """One decoder level. x: the previous level's output (level 4: ``features[4]``), features: the
        encoder's five maps -> (B, num_ch_dec[level], H/2^level, W/2^level)."""
        x = self.upconv0[level](x)
        x = F.interpolate(x, scale_factor=2.0, mode="nearest")
        if level > 0:
            x = torch.cat([x, features[level - 1]], dim=1)
        return self.upconv1[level](x)

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        x = features[-1]
        out = {}
        for level in LEVELS:
            x = self.step(level, x, features)
            out[level] = x
        return out


class DepthDecoder(UNetDecoder):
    """Disparity heads (sigmoid, 1 channel) at levels 0..3: ``head(level, x) -> (B, 1, H/2^level, W/2^level)``
    in (0, 1). ``head`` returns None at level 4 (no head there)."""

    scales = (0, 1, 2, 3)

    def __init__(self, num_ch_enc=ENCODER_CHANNELS, num_ch_dec=DECODER_CHANNELS):
        super().__init__(num_ch_enc, num_ch_dec)
        self.dispconv = nn.ModuleList(conv3x3(self.num_ch_dec[s], 1) for s in self.scales)

    def head(self, level: int, x: torch.Tensor) -> torch.Tensor | None:
        if level not in self.scales:
            return None
        return torch.sigmoid(self.dispconv[level](x))


class LumenDecoder(UNetDecoder):
    """Segmentation head at level 0 only: ``head(0, x) -> (B, num_classes, H, W)`` logits; None at other levels."""

    def __init__(self, num_ch_enc=ENCODER_CHANNELS, num_ch_dec=DECODER_CHANNELS, num_classes: int = 2):
        super().__init__(num_ch_enc, num_ch_dec)
        self.num_classes = num_classes
        self.segconv = conv3x3(self.num_ch_dec[0], num_classes)

    def head(self, level: int, x: torch.Tensor) -> torch.Tensor | None:
        if level != 0:
            return None
        return self.segconv(x)
