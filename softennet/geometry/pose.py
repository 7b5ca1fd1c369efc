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
    """Rotation matrices of axis-angle vectors.

    Args:
        aa: (B, 3) float axis-angle (axis * angle, radians).

    Returns:
        (B, 3, 3) rotations, the dtype of ``aa``.

    Example:
        >>> R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, torch.pi / 2]]))
        >>> (R[0].round(decimals=6) + 0.0).tolist()  # + 0.0: no -0.0
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    if aa.shape[-1] != 3:
        raise ValueError(f"axis-angle must end in 3 values, got {tuple(aa.shape)}")
    return _kc.axis_angle_to_rotation_matrix(aa)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions in **xyzw** order (SimCol3D's files), normalised first.

    Args:
        q: (B, 4) float ``[x, y, z, w]``.

    Returns:
        (B, 3, 3) rotations, the dtype of ``q``.

    Example:
        >>> quaternion_to_matrix(torch.tensor([[0.0, 0.0, 0.0, 2.0]]))[0].tolist()
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must end in 4 values (x, y, z, w), got {tuple(q.shape)}")
    wxyz = torch.cat([q[..., 3:4], q[..., 0:3]], dim=-1)
    return _kc.quaternion_to_rotation_matrix(wxyz)


def rt_to_matrix(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The homogeneous pose ``[R | t]`` of a rotation and a translation.

    Args:
        R: (..., 3, 3) float rotation.
        t: (..., 3) translation (cm).

    Returns:
        (..., 4, 4) pose, the dtype and device of ``R``.

    Example:
        >>> rt_to_matrix(torch.eye(3), torch.tensor([1.0, 2.0, 3.0]))[:, 3].tolist()
        [1.0, 2.0, 3.0, 1.0]
    """
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def pose_vec_to_matrix(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """The pose ``[R | t]`` of the pose network's 6-vector (rotation applied first).

    Args:
        axis_angle: (B, 3) float axis-angle (radians).
        translation: (B, 3) translation (cm).

    Returns:
        (B, 4, 4) poses, the dtype of ``axis_angle``.

    Example:
        >>> pose_vec_to_matrix(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 1.0]]))[0, :3, 3].tolist()
        [0.0, 0.0, 1.0]
    """
    return rt_to_matrix(axis_angle_to_matrix(axis_angle), translation)


def unity_to_right_handed(P: torch.Tensor) -> torch.Tensor:
    """``F P F`` with ``F = diag(1, -1, 1, 1)``: Unity's left-handed poses as right-handed ones
    (its own inverse). Elementwise form: entry (i, j) is multiplied by ``F_i * F_j``.

    Args:
        P: (..., 4, 4) float poses (tensor or array-like).

    Returns:
        (..., 4, 4) poses, the dtype of ``P``.

    Example:
        >>> unity_to_right_handed(torch.eye(4) + torch.ones(4, 4))[1].tolist()
        [-1.0, 2.0, -1.0, -1.0]
    """
    P = torch.as_tensor(P)
    f = torch.tensor(_F_DIAG, dtype=P.dtype, device=P.device)
    return P * f[:, None] * f[None, :]


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid poses: ``[R^T | -R^T t]``.

    Args:
        T: (..., 4, 4) float rigid poses.

    Returns:
        (..., 4, 4) inverses, the dtype of ``T``.

    Example:
        >>> T = rt_to_matrix(torch.eye(3), torch.tensor([1.0, 2.0, 3.0]))
        >>> invert_pose(T)[:3, 3].tolist()
        [-1.0, -2.0, -3.0]
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return rt_to_matrix(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply poses to points: ``R p + t`` for each point.

    Args:
        T: (B, 4, 4) float poses.
        points: (B, N, 3) points (cm).

    Returns:
        (B, N, 3) transformed points, the dtype of ``points``.

    Example:
        >>> T = rt_to_matrix(torch.eye(3), torch.tensor([0.0, 0.0, 1.0]))[None]
        >>> transform_points(T, torch.ones(1, 2, 3)).tolist()
        [[[1.0, 1.0, 2.0], [1.0, 1.0, 2.0]]]
    """
    return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
