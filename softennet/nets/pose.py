"""Pose decoder on the shared depth encoder (Monodepth2's "shared" pose model; docs/method.md#pose-network).

Each frame goes through the depth encoder; this decoder takes the last feature map of each frame:
1x1 squeeze (512 -> 256) + ReLU per frame, concatenated (target first, then source), conv3x3
(512 -> 256) + ReLU, conv3x3 (256 -> 256) + ReLU, conv1x1 (256 -> 6), averaged over space and scaled
by ``scale`` (Monodepth2's 0.01; ``model.pose_scale``). The six numbers are axis-angle (radians) then translation (scene units, cm) of T_{t->s}.
"""
from __future__ import annotations

import torch
from torch import nn

from softennet.geometry.pose import pose_vec_to_matrix


class PoseDecoder(nn.Module):
    """forward(feat_target (B, C, h, w), feat_source (B, C, h, w)) -> (axis_angle (B, 3), translation (B, 3))."""

    def __init__(self, in_channels: int = 512, num_frames: int = 2, scale: float = 0.01):
        super().__init__()
        self.num_frames = num_frames
        self.scale = scale
        self.squeeze = nn.Conv2d(in_channels, 256, 1)
        self.pose0 = nn.Conv2d(num_frames * 256, 256, 3, padding=1)
        self.pose1 = nn.Conv2d(256, 256, 3, padding=1)
        self.pose2 = nn.Conv2d(256, 6, 1)
        self.relu = nn.ReLU()

    def forward(self, *features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if len(features) != self.num_frames:
            raise ValueError(f"pose decoder: expected {self.num_frames} feature maps, got {len(features)}")
        x = torch.cat([self.relu(self.squeeze(f)) for f in features], dim=1)
        x = self.relu(self.pose0(x))
        x = self.relu(self.pose1(x))
        out = self.scale * self.pose2(x).mean(dim=(2, 3))  # (B, 6)
        return out[:, :3], out[:, 3:]

    def matrix(self, *features: torch.Tensor) -> torch.Tensor:
        """The same as forward, as a (B, 4, 4) float32 rigid transform: the convolutions run in the
        caller's autocast dtype, the rotation (and whatever geometry follows) in float32."""
        axis_angle, translation = self(*features)
        with torch.autocast(device_type=axis_angle.device.type, enabled=False):
            return pose_vec_to_matrix(axis_angle.float(), translation.float())
