"""Shading of wall hits: two point lights riding on the camera, Lambertian + Blinn-Phong specular.

Radiance at a hit ``P`` (camera frame, cm) with inward unit normal ``n`` and albedo ``a``::

    L = sum_lights  c_light * [ a * max(n.l, 0) + k_s * max(n.h, 0)^shininess * [n.l > 0] ] / |P - P_light|^2

``l`` points from ``P`` to the light, ``h`` is the half vector of ``l`` and the view direction.
The inverse-square fall-off is what makes a point's brightness change from frame to frame as the
camera moves; the specular lobe violates the Lambertian assumption on purpose. The pixel value
is ``(exposure * L * exp(-|P| / extinction))^(1/2.2)`` clipped to [0, 1] (the extinction fades the
far lumen to black before the trace gives up). Albedo-only mode skips all of that and writes
``a^(1/2.2)``: a pure function of the surface point, for photometric warp checks.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from softennet.data.phantom.texture import Material

GAMMA = 2.2


@dataclass(frozen=True)
class Lighting:
    """Light rig variant (UCL-style L1..L3): two lights at ``offsets`` (cm, camera frame)."""

    name: str
    offsets: tuple[tuple[float, float, float], tuple[float, float, float]]
    colour: tuple[float, float, float]
    exposure: float          # scales the radiance before gamma (cm^2: 1 / distance^2 units)
    specular_gain: float     # multiplies the material's specular albedo
    extinction: float        # cm: exp(-distance / extinction) attenuation of the far lumen


LIGHTINGS = (
    Lighting("L1", ((-0.25, 0.0, 0.0), (0.25, 0.0, 0.0)), (1.0, 1.0, 1.0), 3.0, 1.0, 14.0),
    Lighting("L2", ((0.0, -0.2, 0.0), (0.0, 0.2, 0.0)), (1.0, 0.88, 0.75), 2.0, 0.7, 11.0),
    Lighting("L3", ((-0.3, -0.3, 0.0), (0.3, 0.3, 0.0)), (0.92, 0.96, 1.0), 4.5, 1.5, 18.0),
)


def shade(points: torch.Tensor, normal: torch.Tensor, albedo: torch.Tensor, material: Material,
          lighting: Lighting) -> torch.Tensor:
    """Display value (N, 3) in [0, 1] of hits ``points`` (N, 3) cm with inward ``normal`` (N, 3), ``albedo`` (N, 3)."""
    dist = points.norm(dim=1, keepdim=True).clamp_min(1e-6)
    view = -points / dist
    colour = torch.tensor(lighting.colour, dtype=points.dtype)
    total = torch.zeros_like(albedo)
    ks = material.specular * lighting.specular_gain
    for off in lighting.offsets:
        to_light = torch.tensor(off, dtype=points.dtype) - points
        d2 = (to_light * to_light).sum(1, keepdim=True).clamp_min(1e-6)
        l_dir = to_light / d2.sqrt()
        ndl = (normal * l_dir).sum(1, keepdim=True).clamp_min(0)
        half = l_dir + view
        half = half / half.norm(dim=1, keepdim=True).clamp_min(1e-9)
        ndh = (normal * half).sum(1, keepdim=True).clamp_min(0)
        spec = ks * ndh.pow(material.shininess) * (ndl > 0)
        total = total + colour * (albedo * ndl + spec) / d2
    value = lighting.exposure * total * torch.exp(-dist / lighting.extinction)
    return value.clamp(0, 1).pow(1 / GAMMA)


def albedo_only(albedo: torch.Tensor) -> torch.Tensor:
    """Display value (N, 3) of the bare albedo (no lights, no fall-off)."""
    return albedo.clamp(0, 1).pow(1 / GAMMA)
