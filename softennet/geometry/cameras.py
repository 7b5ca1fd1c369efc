"""Pinhole and double-sphere cameras: batched, differentiable projection and unprojection.

Conventions (docs/INTERFACES.md):

- ``cam (B, 6) = [fx, fy, cx, cy, xi, alpha]`` in pixels of the image it is used with; the model is a
  plain string, ``"pinhole"`` or ``"double_sphere"``. A pinhole camera has ``xi = alpha = 0``.
- Pixel centres sit at integer coordinates, ``u`` = column, ``v`` = row, ``(0, 0)`` is the centre of
  the top-left pixel.
- Depth is z-depth for both models: :func:`unproject` returns rays scaled to ``z == 1``, so
  ``point = ray * depth``. Points with ``z <= 0`` have no z-depth and are flagged invalid, on top of
  the double sphere's own valid domains (Usenko et al. 2018; docs/method.md#double-sphere).

Invalid entries carry finite placeholder values (never NaN), so gradients through the valid ones
stay clean; always combine results with the returned ``valid`` mask.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from softennet.registry import CAMERAS

# Smallest z (cm) treated as in front of the camera; guards the divisions.
_EPS_Z = 1e-6


def _check_cam(cam: torch.Tensor, batch: int) -> None:
    if cam.ndim != 2 or cam.shape[-1] != 6:
        raise ValueError(f"cam must have shape (B, 6) = [fx, fy, cx, cy, xi, alpha], got {tuple(cam.shape)}")
    if cam.shape[0] not in (1, batch):
        raise ValueError(f"cam batch {cam.shape[0]} does not match points batch {batch}")


def _split(cam: torch.Tensor):
    """(B, 6) -> six (B, 1) tensors, broadcastable against (B, N)."""
    return [cam[:, i:i + 1] for i in range(6)]


def _ds_w2(xi: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Double-sphere projection bound: a point is projectable iff ``z > -w2 * |p|``."""
    w1 = torch.where(alpha <= 0.5, alpha / (1 - alpha).clamp_min(1e-12), (1 - alpha) / alpha.clamp_min(1e-12))
    return (w1 + xi) / torch.sqrt(2 * w1 * xi + xi * xi + 1)


def _pinhole_project(x, y, z, xi, alpha):
    """Denominator of ``u = fx x / den + cx`` and validity (B, N): the pinhole divides by z."""
    return z, z > _EPS_Z


def _double_sphere_project(x, y, z, xi, alpha):
    """The double sphere's denominator ``alpha d2 + (1 - alpha)(xi d1 + z)`` and its valid domain."""
    d1 = torch.sqrt(x * x + y * y + z * z)
    k = xi * d1 + z
    d2 = torch.sqrt(x * x + y * y + k * k)
    den = alpha * d2 + (1 - alpha) * k
    return den, (z > _EPS_Z) & (z > -_ds_w2(xi, alpha) * d1) & (den > 0)


def _pinhole_unproject(mx, my, xi, alpha):
    """Rays (B, N, 3) with z == 1 from normalised coordinates (B, N); every pixel is valid."""
    ones = torch.ones_like(mx)
    return torch.stack([mx, my, ones], dim=-1), torch.ones_like(mx, dtype=torch.bool)


def _double_sphere_unproject(mx, my, xi, alpha):
    """Rays (B, N, 3) scaled to z == 1 and validity (B, N) of the double sphere (Usenko et al. 2018)."""
    r2 = mx * mx + my * my
    lim = 1 - (2 * alpha - 1) * r2  # > 0 is the unprojection domain when alpha > 0.5
    valid = (alpha <= 0.5) | (lim > 0)
    mz = (1 - alpha * alpha * r2) / (alpha * torch.sqrt(lim.clamp_min(1e-12)) + 1 - alpha)
    disc = mz * mz + (1 - xi * xi) * r2
    valid = valid & (disc >= 0)
    s = (mz * xi + torch.sqrt(disc.clamp_min(1e-12))) / (mz * mz + r2).clamp_min(1e-12)
    rz = s * mz - xi
    valid = valid & (rz > _EPS_Z)
    rz_safe = torch.where(valid, rz, torch.ones_like(rz))
    scale = torch.where(valid, s / rz_safe, torch.zeros_like(s))
    rays = torch.stack([scale * mx, scale * my, torch.ones_like(mx)], dim=-1)
    return rays, valid


@dataclass(frozen=True)
class CameraKernels:
    """One camera model's formulas, registered in :data:`softennet.registry.CAMERAS`.

    ``project(x, y, z, xi, alpha) -> (den, valid)``: camera-frame coordinates (B, N) and the model's
    parameters (B, 1) to the denominator of ``u = fx x / den + cx``, ``v = fy y / den + cy`` and the
    (B, N) bool validity (``z > 0`` included). ``unproject(mx, my, xi, alpha) -> (rays (B, N, 3), valid
    (B, N))``: normalised coordinates ``(u - cx) / fx``, ``(v - cy) / fy`` to rays with z == 1."""

    project: Callable
    unproject: Callable


PINHOLE = CameraKernels(_pinhole_project, _pinhole_unproject)
DOUBLE_SPHERE = CameraKernels(_double_sphere_project, _double_sphere_unproject)


# A registry lookup imports the model's module (importlib), which torch.compile cannot trace: the
# formulas are looked up once per model and kept here, and those of the models this module
# registers are here from the start, so a compiled step never imports.
_LOADED: dict[str, CameraKernels] = {
    name: globals()[CAMERAS.get(name).target.partition(":")[2]] for name in CAMERAS.names()
    if CAMERAS.get(name).target.partition(":")[0] == __name__}


def _kernels(model: str) -> CameraKernels:
    if model not in _LOADED:  # a RegistryError (a ValueError) lists the models
        _LOADED[model] = CAMERAS.load(model, where="camera model")
    return _LOADED[model]


def project(points: torch.Tensor, cam: torch.Tensor, model: str = "pinhole"):
    """Project camera-frame points to pixels.

    Args:
        points: (B, N, 3) camera-frame points (cm, any consistent unit).
        cam: (B, 6) ``[fx, fy, cx, cy, xi, alpha]`` (pixels; xi, alpha unitless).
        model: a camera model of :data:`softennet.registry.CAMERAS` (``"pinhole"``, ``"double_sphere"``).

    Returns:
        uv: (B, N, 2) pixel coordinates (u = column, v = row), the dtype of ``points``.
        valid: (B, N) bool, True where the projection exists and ``z > 0``.

    Example:
        >>> cam = torch.tensor([[100.0, 100.0, 32.0, 24.0, 0.0, 0.0]])
        >>> uv, valid = project(torch.tensor([[[1.0, 0.5, 2.0], [0.0, 0.0, -1.0]]]), cam)
        >>> uv[0, 0].tolist(), valid.tolist()
        ([82.0, 49.0], [[True, False]])
    """
    kernels = _kernels(model)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
    _check_cam(cam, points.shape[0])
    fx, fy, cx, cy, xi, alpha = _split(cam.to(points))
    x, y, z = points.unbind(-1)
    den, valid = kernels.project(x, y, z, xi, alpha)
    den = torch.where(valid, den, torch.ones_like(den))
    u = fx * x / den + cx
    v = fy * y / den + cy
    return torch.stack([u, v], dim=-1), valid


def unproject(uv: torch.Tensor, cam: torch.Tensor, model: str = "pinhole"):
    """Back-project pixels to rays with ``z == 1`` (multiply by z-depth to get points).

    Args:
        uv: (B, N, 2) pixel coordinates.
        cam: (B, 6) ``[fx, fy, cx, cy, xi, alpha]``.
        model: a camera model of :data:`softennet.registry.CAMERAS` (``"pinhole"``, ``"double_sphere"``).

    Returns:
        rays: (B, N, 3) with ``rays[..., 2] == 1`` (placeholder ``(0, 0, 1)`` where invalid), the
        dtype of ``uv``.
        valid: (B, N) bool: inside the model's unprojection domain and looking forward (ray z > 0).

    Example:
        >>> cam = torch.tensor([[100.0, 100.0, 32.0, 24.0, 0.0, 0.0]])
        >>> rays, valid = unproject(torch.tensor([[[82.0, 49.0]]]), cam)
        >>> rays.tolist(), valid.tolist()
        ([[[0.5, 0.25, 1.0]]], [[True]])
    """
    kernels = _kernels(model)
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (B, N, 2), got {tuple(uv.shape)}")
    _check_cam(cam, uv.shape[0])
    fx, fy, cx, cy, xi, alpha = _split(cam.to(uv))
    mx = (uv[..., 0] - cx) / fx
    my = (uv[..., 1] - cy) / fy
    return kernels.unproject(mx, my, xi, alpha)


def pixel_grid(H: int, W: int, device=None, dtype=None) -> torch.Tensor:
    """All pixel centres of an (H, W) image, row-major.

    Args:
        H, W: image height and width (pixels).
        device, dtype: of the result (default: the CPU and the default float dtype).

    Returns:
        (H*W, 2) ``[u, v]`` with ``[i*W + j] = (u=j, v=i)``.

    Example:
        >>> pixel_grid(2, 3).tolist()
        [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]
    """
    dtype = dtype or torch.get_default_dtype()
    v, u = torch.meshgrid(torch.arange(H, device=device, dtype=dtype),
                          torch.arange(W, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


def scale_cam(cam: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Camera for an image resized by ``sx = W1/W0`` and ``sy = H1/H0``.

    Pixel centres map as ``u1 = (u0 + 0.5) * sx - 0.5``: fx, fy scale; cx, cy take the half-pixel
    shift; xi and alpha are unchanged.

    Args:
        cam: (6,) or (B, 6) float ``[fx, fy, cx, cy, xi, alpha]`` of the original image.
        sx, sy: width and height ratios of the resized image to the original.

    Returns:
        a new tensor of ``cam``'s shape and dtype for the resized image.

    Example:
        >>> scale_cam(torch.tensor([100.0, 100.0, 31.5, 23.5, 0.0, 0.0]), 0.5, 0.5).tolist()
        [50.0, 50.0, 15.5, 11.5, 0.0, 0.0]
    """
    if cam.shape[-1] != 6:
        raise ValueError(f"cam must end in 6 values [fx, fy, cx, cy, xi, alpha], got {tuple(cam.shape)}")
    out = cam.clone()
    out[..., 0] = cam[..., 0] * sx
    out[..., 1] = cam[..., 1] * sy
    out[..., 2] = (cam[..., 2] + 0.5) * sx - 0.5
    out[..., 3] = (cam[..., 3] + 0.5) * sy - 0.5
    return out


def make_cam(fx: float, fy: float, cx: float, cy: float, xi: float = 0.0, alpha: float = 0.0,
             dtype=None) -> torch.Tensor:
    """A camera tensor from its parameters.

    Args:
        fx, fy, cx, cy: focal lengths and principal point (pixels).
        xi, alpha: double-sphere parameters (0, 0: pinhole).
        dtype: of the result (default: the default float dtype).

    Returns:
        (6,) ``[fx, fy, cx, cy, xi, alpha]``.

    Example:
        >>> make_cam(100, 100, 32, 24).tolist()
        [100.0, 100.0, 32.0, 24.0, 0.0, 0.0]
    """
    return torch.tensor([fx, fy, cx, cy, xi, alpha], dtype=dtype or torch.get_default_dtype())


def cam_from_K(K, xi: float = 0.0, alpha: float = 0.0) -> torch.Tensor:
    """A camera tensor from an intrinsic matrix.

    Args:
        K: (3, 3) or (B, 3, 3) intrinsic matrix, torch or array-like (integers become float32).
        xi, alpha: double-sphere parameters to add (0, 0: pinhole).

    Returns:
        (6,) or (B, 6) ``[fx, fy, cx, cy, xi, alpha]``, the dtype of ``K``.

    Example:
        >>> cam_from_K([[100.0, 0.0, 32.0], [0.0, 90.0, 24.0], [0.0, 0.0, 1.0]]).tolist()
        [100.0, 90.0, 32.0, 24.0, 0.0, 0.0]
    """
    K = torch.as_tensor(K)
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (3, 3) or (B, 3, 3), got {tuple(K.shape)}")
    if not K.is_floating_point():
        K = K.to(torch.float32)
    parts = [K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2],
             torch.full_like(K[..., 0, 0], xi), torch.full_like(K[..., 0, 0], alpha)]
    return torch.stack(parts, dim=-1)


def cam_to_K(cam: torch.Tensor) -> torch.Tensor:
    """The pinhole intrinsic matrix of a camera tensor (xi, alpha dropped).

    Args:
        cam: (..., 6) ``[fx, fy, cx, cy, xi, alpha]``.

    Returns:
        (..., 3, 3) ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, the dtype of ``cam``.

    Example:
        >>> cam_to_K(torch.tensor([100.0, 90.0, 32.0, 24.0, 0.0, 0.0])).tolist()
        [[100.0, 0.0, 32.0], [0.0, 90.0, 24.0], [0.0, 0.0, 1.0]]
    """
    fx, fy, cx, cy = cam[..., 0], cam[..., 1], cam[..., 2], cam[..., 3]
    z, o = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([fx, z, cx], -1), torch.stack([z, fy, cy], -1), torch.stack([z, z, o], -1)]
    return torch.stack(rows, dim=-2)


def fov_focal(size: int, fov_deg: float) -> float:
    """Pinhole focal length giving a field of view across an image (edge to edge).

    Args:
        size: image width (or height) in pixels.
        fov_deg: field of view across it, degrees.

    Returns:
        float: the focal length in pixels (no tensor).

    Example:
        >>> round(fov_focal(64, 90.0), 6)
        32.0
    """
    return size / 2 / math.tan(math.radians(fov_deg) / 2)
