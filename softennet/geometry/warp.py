"""View synthesis: warp a source frame into the target view from target depth and relative pose.

docs/method.md#view-synthesis: ``P_t = unproject(p_t) * D_t``; ``p_s = project(T_t2s P_t)``; ``Î_t = I_s`` sampled
bilinearly at ``p_s``. Pixel convention (docs/INTERFACES.md): pixel centres at integers, sampled with
``grid_sample(..., align_corners=True)`` after ``x_n = 2u/(W-1) - 1``.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from softennet.geometry.cameras import pixel_grid, project, unproject
from softennet.geometry.pose import transform_points


def _normalise(coords: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(B, H', W', 2) pixel (u, v) -> grid_sample's [-1, 1] for align_corners=True."""
    scale = coords.new_tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)])
    return coords * scale - 1.0


def sample_at(tensor: torch.Tensor, coords: torch.Tensor, mode: str = "bilinear",
              padding_mode: str = "border") -> torch.Tensor:
    """Sample a source-frame map at pixel coordinates.

    Args:
        tensor: (B, C, H, W) map in the source frame (image, depth, ...).
        coords: (B, H', W', 2) pixel coordinates (u = column, v = row) into ``tensor``.
        mode / padding_mode: passed to ``grid_sample`` (always ``align_corners=True``).

    Returns:
        (B, C, H', W') sampled values, the dtype of ``tensor``; outside the image the border value
        is repeated (mask it).

    Example:
        >>> image = torch.arange(6.0).reshape(1, 1, 2, 3)
        >>> sample_at(image, torch.tensor([[[[0.5, 0.0], [2.0, 1.0]]]])).tolist()
        [[[[0.5, 5.0]]]]
    """
    if tensor.ndim != 4:
        raise ValueError(f"tensor must have shape (B, C, H, W), got {tuple(tensor.shape)}")
    if coords.ndim != 4 or coords.shape[-1] != 2 or coords.shape[0] != tensor.shape[0]:
        raise ValueError(f"coords must have shape (B, H, W, 2) with B = {tensor.shape[0]}, got {tuple(coords.shape)}")
    H, W = tensor.shape[-2:]
    grid = _normalise(coords.to(tensor.dtype), H, W)
    return F.grid_sample(tensor, grid, mode=mode, padding_mode=padding_mode, align_corners=True)


def view_synthesis(source: torch.Tensor, depth_t: torch.Tensor, T_t2s: torch.Tensor, cam: torch.Tensor,
                   model: str = "pinhole") -> dict:
    """Reconstruct the target frame from the source frame.

    Args:
        source: (B, C, H, W) float source image (or any source-frame map).
        depth_t: (B, 1, H, W) target z-depth (cm), > 0 where meaningful.
        T_t2s: (B, 4, 4) target-camera to source-camera pose (``P_s = T_t2s @ P_t``).
        cam: (B, 6) or (6,) ``[fx, fy, cx, cy, xi, alpha]`` for (H, W); the same camera for both frames.
        model: ``"pinhole"`` or ``"double_sphere"``.

    Returns:
        dict with
        ``image`` (B, C, H, W): source sampled at the projected coordinates (the paper's Î_t);
        ``mask`` (B, 1, H, W) float M_ego: 1 where the target pixel unprojects, has positive depth,
        lands in front of the source camera with a valid projection, and inside the source image
        (``0 <= u <= W-1``, ``0 <= v <= H-1``);
        ``coords`` (B, H, W, 2): projected source pixel coordinates (u, v);
        ``depth_in_source`` (B, 1, H, W): z of ``T_t2s P_t`` (the paper's D̂_s^t);
        ``sample``: ``f(tensor (B, C', H, W)) -> (B, C', H, W)``, :func:`sample_at` at these coordinates.
        Tensors have the dtype of ``source`` (``coords``, ``depth_in_source``: of ``depth_t``).

    Example:
        >>> source = torch.rand(1, 3, 4, 5)
        >>> out = view_synthesis(source, torch.ones(1, 1, 4, 5), torch.eye(4)[None],
        ...                      torch.tensor([5.0, 5.0, 2.0, 1.5, 0.0, 0.0]))
        >>> torch.allclose(out["image"], source, atol=1e-5), out["mask"].shape, int(out["mask"].sum())
        (True, torch.Size([1, 1, 4, 5]), 20)
    """
    if source.ndim != 4:
        raise ValueError(f"source must have shape (B, C, H, W), got {tuple(source.shape)}")
    B, _, H, W = source.shape
    if depth_t.shape != (B, 1, H, W):
        raise ValueError(f"depth_t must have shape {(B, 1, H, W)}, got {tuple(depth_t.shape)}")
    if T_t2s.shape != (B, 4, 4):
        raise ValueError(f"T_t2s must have shape {(B, 4, 4)}, got {tuple(T_t2s.shape)}")
    if cam.ndim == 1:
        cam = cam[None]
    cam = cam.to(depth_t).expand(B, 6)

    grid = pixel_grid(H, W, device=depth_t.device, dtype=depth_t.dtype).expand(B, H * W, 2)
    rays, ok_t = unproject(grid, cam, model)
    z_t = depth_t.reshape(B, H * W, 1)
    points_s = transform_points(T_t2s.to(depth_t), rays * z_t)
    uv, ok_s = project(points_s, cam, model)

    u, v = uv[..., 0], uv[..., 1]
    # a rounding-sized tolerance keeps the border pixels of an identity warp inside
    tol = 1e-4
    inside = (u >= -tol) & (u <= W - 1 + tol) & (v >= -tol) & (v <= H - 1 + tol)
    valid = ok_t & ok_s & inside & (z_t[..., 0] > 0)

    coords = uv.reshape(B, H, W, 2)
    return {
        "image": sample_at(source, coords),
        "mask": valid.reshape(B, 1, H, W).to(source.dtype),
        "coords": coords,
        "depth_in_source": points_s[..., 2].reshape(B, 1, H, W),
        "sample": functools.partial(sample_at, coords=coords),
    }
