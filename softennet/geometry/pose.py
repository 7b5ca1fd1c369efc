"""Rigid poses as 4x4 right-handed matrices (rotations through kornia).

``T_t2s (B, 4, 4)`` maps target-camera points to source-camera points: ``P_s = T_t2s @ P_t``.
Camera-to-world poses ``P`` give ``T_t2s = inv(P_s) @ P_t``.
"""
from __future__ import annotations

import torch
from kornia.geometry import conversions as _kc

# Unity (left-handed, y up) <-> right-handed: flip the y axis on both sides.
_F_DIAG = (1.0, -1.0, 1.0, 1.0)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle (radians, axis * angle) -> (B, 3, 3) rotation."""
    if aa.shape[-1] != 3:
        raise ValueError(f"axis-angle must end in 3 values, got {tuple(aa.shape)}")
    return _kc.axis_angle_to_rotation_matrix(aa)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(B, 4) quaternion in **xyzw** order (SimCol3D's files) -> (B, 3, 3) rotation (normalised first)."""
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must end in 4 values (x, y, z, w), got {tuple(q.shape)}")
    wxyz = torch.cat([q[..., 3:4], q[..., 0:3]], dim=-1)
    return _kc.quaternion_to_rotation_matrix(wxyz)


def rt_to_matrix(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous pose."""
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def pose_vec_to_matrix(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle + (B, 3) translation -> (B, 4, 4) ``[R | t]`` (rotation applied first)."""
    return rt_to_matrix(axis_angle_to_matrix(axis_angle), translation)


def unity_to_right_handed(P: torch.Tensor) -> torch.Tensor:
    """``F P F`` with ``F = diag(1, -1, 1, 1)`` for (..., 4, 4) poses (its own inverse).

    Elementwise form: entry (i, j) is multiplied by ``F_i * F_j``.
    """
    P = torch.as_tensor(P)
    f = torch.tensor(_F_DIAG, dtype=P.dtype, device=P.device)
    return P * f[:, None] * f[None, :]


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid (..., 4, 4) poses: ``[R^T | -R^T t]``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return rt_to_matrix(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B, 4, 4) poses to (B, N, 3) points -> (B, N, 3)."""
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
