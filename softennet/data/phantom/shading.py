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
    px, py, pz = points.unbind(1)
    nx, ny, nz = normal.unbind(1)
    dist2 = torch.addcmul(torch.addcmul(px * px, py, py), pz, pz).clamp_min_(1e-12)
    inv_dist = torch.rsqrt(dist2)
    vx, vy, vz = -px * inv_dist, -py * inv_dist, -pz * inv_dist  # view direction
    ks = material.specular * lighting.specular_gain
    diffuse = torch.zeros_like(px)
    specular = torch.zeros_like(px)
    for ox, oy, oz in lighting.offsets:
        lx, ly, lz = ox - px, oy - py, oz - pz
        d2 = torch.addcmul(torch.addcmul(lx * lx, ly, ly), lz, lz).clamp_min_(1e-6)
        inv_d2 = 1.0 / d2
        inv_d = torch.sqrt(inv_d2)
        lx, ly, lz = lx * inv_d, ly * inv_d, lz * inv_d
        ndl = torch.addcmul(torch.addcmul(nx * lx, ny, ly), nz, lz).clamp_min_(0)
        hx, hy, hz = lx + vx, ly + vy, lz + vz
        inv_h = torch.rsqrt(torch.addcmul(torch.addcmul(hx * hx, hy, hy), hz, hz).clamp_min_(1e-18))
        ndh = (torch.addcmul(torch.addcmul(nx * hx, ny, hy), nz, hz) * inv_h).clamp_min_(1e-30)
        # Blinn-Phong lobe, only where the light reaches the surface (the exponent is floored: tiny
        # lobes would be denormal floats, which are ~50x slower to compute and below 8-bit anyway)
        lobe = torch.exp((torch.log(ndh) * material.shininess).clamp_min_(-60.0)) * (ndl > 0)
        diffuse = torch.addcmul(diffuse, ndl, inv_d2)
        specular = torch.addcmul(specular, lobe, inv_d2)
    colour = torch.tensor(lighting.colour, dtype=points.dtype)
    total = (albedo * diffuse[:, None] + (ks * specular)[:, None]) * colour
    fade = lighting.exposure * torch.exp(dist2.sqrt() * (-1.0 / lighting.extinction))
    return (total * fade[:, None]).clamp_(0, 1).pow_(1 / GAMMA)


def albedo_only(albedo: torch.Tensor) -> torch.Tensor:
    """Display value (N, 3) of the bare albedo (no lights, no fall-off)."""
    return albedo.clamp(0, 1).pow(1 / GAMMA)
