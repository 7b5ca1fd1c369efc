"""Procedural colon-wall albedo in tube coordinates (s along the colon, theta around it), mip-mapped.

The pattern is built from band-limited Gaussian noise (FFT filtered, hence periodic in theta):
vessels are the zero-level lines of two noise fields (a coarse network and fine capillaries),
drawn with a Gaussian cross-profile a few texels wide; a smooth low-frequency field modulates
the base colour (mottling) and switches the vessels off in broad low-texture patches. The
texture is a function of the surface point only, so it moves with the wall between frames.

Sampling is trilinear over a 2x mip pyramid, the level picked from each pixel's footprint on the
wall, so distant wall is low-passed instead of aliased (aliasing would break the frame-to-frame
consistency the photometric warp relies on).

Texture arrays are (3, H_s, W_theta) float32 linear albedo in [0, 1]; row ``j`` is at
``s = j * texel`` cm, column ``k`` at ``theta = -pi + 2 pi k / W_theta``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class Material:
    """Wall appearance (UCL-style texture variant T1..T3). Colours are linear RGB albedo."""

    name: str
    base: tuple[float, float, float]
    vessel: tuple[float, float, float]
    vessel_strength: float     # opacity of the coarse vessel network
    capillary_strength: float  # opacity of the fine capillaries
    vessel_scale: float        # cm: typical spacing of the coarse vessels
    low_texture: float         # fraction of the wall in low-texture patches (0..1)
    mottle: float              # relative amplitude of the low-frequency colour variation
    specular: float            # specular albedo (Blinn-Phong)
    shininess: float


MATERIALS = (
    Material("T1", (0.80, 0.42, 0.36), (0.45, 0.08, 0.08), 0.75, 0.35, 1.8, 0.30, 0.12, 0.30, 40.0),
    Material("T2", (0.72, 0.30, 0.25), (0.35, 0.05, 0.06), 0.85, 0.45, 1.4, 0.15, 0.18, 0.55, 90.0),
    Material("T3", (0.86, 0.58, 0.47), (0.55, 0.18, 0.15), 0.60, 0.25, 2.4, 0.45, 0.08, 0.15, 20.0),
)


def _bandpass_noise(rng: np.random.Generator, shape: tuple[int, int], texel: float, wavelength: float,
                    bandwidth: float = 0.6) -> np.ndarray:
    """Zero-mean, unit-std Gaussian noise band-limited to ``wavelength`` cm (log-Gaussian band).

    Smooth fields are synthesised on a grid coarser by a power of two (still >= 8 samples per
    wavelength) and upsampled bilinearly, periodic along theta: the FFTs shrink accordingly.
    """
    q = 1
    while q < 16 and wavelength / (2 * q * texel) >= 8 and shape[0] % (2 * q) == 0 and shape[1] % (2 * q) == 0:
        q *= 2
    small = _bandpass_noise_full(rng, (shape[0] // q, shape[1] // q), texel * q, wavelength, bandwidth)
    if q == 1:
        return small
    t = torch.from_numpy(small)[None, None]
    t = torch.cat([t[..., -1:], t, t[..., :1]], dim=3)  # wrap theta
    t = F.pad(t, (0, 0, 1, 1), mode="replicate")
    up = F.interpolate(t, scale_factor=q, mode="bilinear", align_corners=False)[0, 0]
    # input sample j sits at output (j + 0.5) q - 0.5; crop the padding back off
    up = up[q:q + shape[0], q:q + shape[1]].numpy()
    return up / max(up.std(), 1e-12)


def _bandpass_noise_full(rng: np.random.Generator, shape: tuple[int, int], texel: float, wavelength: float,
                         bandwidth: float) -> np.ndarray:
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0], d=texel)[:, None]
    fx = np.fft.rfftfreq(shape[1], d=texel)[None, :]
    fr = np.sqrt(fx ** 2 + fy ** 2)
    f0 = 1.0 / wavelength
    with np.errstate(divide="ignore"):
        band = np.exp(-0.5 * (np.log(np.maximum(fr, 1e-12) / f0) / bandwidth) ** 2)
    band[fr == 0] = 0
    out = np.fft.irfft2(np.fft.rfft2(white) * band, s=shape)
    return out / max(out.std(), 1e-12)


def _lines(noise: np.ndarray, width: float) -> np.ndarray:
    """Soft lines along the zero set of a unit-std noise field: ``exp(-(n / (w |grad n|))^2)``-like."""
    gy, gx = np.gradient(noise)
    g = np.sqrt(gx ** 2 + gy ** 2) + 1e-6
    return np.exp(-((noise / (width * g)) ** 2))


def make_texture(rng: np.random.Generator, length: float, radius: float, material: Material,
                 texel: float = 0.025, width_theta: int = 512) -> np.ndarray:
    """Albedo texture (3, H_s, W_theta) float32 for ``length`` cm of colon of nominal ``radius`` cm."""
    h = int(math.ceil(length / texel)) + 2
    h += (-h) % 32  # room for 5 mip levels
    # square-ish texels: the theta spacing at the nominal radius close to ``texel``
    shape = (h, width_theta)
    tex_theta = 2 * math.pi * radius / width_theta
    # the noise is generated on an isotropic grid in texel units, then read as (s, theta)
    t = 0.5 * (texel + tex_theta)
    coarse = _bandpass_noise(rng, shape, t, material.vessel_scale)
    fine = _bandpass_noise(rng, shape, t, material.vessel_scale * 0.35)
    patches = _bandpass_noise(rng, shape, t, 6.0, 0.5)
    mottle = _bandpass_noise(rng, shape, t, 2.5, 0.5)
    vessels = _lines(coarse, 1.2)        # line half-width ~1.2 texels
    capillaries = _lines(fine, 1.0)
    # smooth switch into low-texture patches covering ~material.low_texture of the wall
    thr = np.quantile(patches, material.low_texture)
    textured = 1 / (1 + np.exp(-(patches - thr) / 0.15))
    opacity = np.clip(material.vessel_strength * vessels + material.capillary_strength * capillaries, 0, 1)
    opacity = opacity * textured
    base = np.asarray(material.base)[:, None, None] * (1 + material.mottle * np.tanh(mottle))[None]
    vessel = np.asarray(material.vessel)[:, None, None]
    albedo = base * (1 - opacity[None]) + vessel * opacity[None]
    return np.clip(albedo, 0, 1).astype(np.float32)


class MipTexture:
    """2x mip pyramid of a periodic-in-theta texture, sampled trilinearly (torch)."""

    def __init__(self, texture: np.ndarray, texel: float, levels: int = 6):
        if texture.ndim != 3 or texture.shape[0] != 3:
            raise ValueError(f"texture must have shape (3, H, W), got {texture.shape}")
        t = torch.from_numpy(np.ascontiguousarray(texture))[None]
        self.texel = texel
        self.width = texture.shape[2]
        self.levels = []
        for lvl in range(levels):
            if lvl:
                if t.shape[2] < 2 or t.shape[3] < 4:
                    break
                t = F.avg_pool2d(t, 2)
            # one wrapped column each side keeps bilinear sampling periodic in theta
            self.levels.append(torch.cat([t[..., -1:], t, t[..., :1]], dim=3).contiguous())

    def sample(self, s: torch.Tensor, cos_t: torch.Tensor, sin_t: torch.Tensor,
               footprint: torch.Tensor) -> torch.Tensor:
        """Albedo (N, 3) at arc length ``s`` (N,) cm and angle (cos, sin), low-passed to ``footprint`` cm."""
        theta = torch.atan2(sin_t, cos_t)
        x0 = (theta + math.pi) / (2 * math.pi) * self.width  # level-0 column units
        y0 = s / self.texel
        lod = torch.log2((footprint / self.texel).clamp_min(1.0)).clamp_max(len(self.levels) - 1)
        lo = lod.floor()
        w_hi = lod - lo
        # bucket the samples by level once (stable sort), then each level samples a contiguous run:
        # its own samples at weight 1 - w_hi and the level below's at weight w_hi
        order = torch.sort(lo.to(torch.uint8), stable=True).indices  # uint8 keys: a radix sort
        counts = torch.bincount(lo.long(), minlength=len(self.levels)).tolist()
        xs, ys, wh = x0.index_select(0, order), y0.index_select(0, order), w_hi.index_select(0, order)
        acc = torch.zeros(s.shape[0], 3, dtype=s.dtype)
        ends = [0]
        for c in counts:
            ends.append(ends[-1] + c)
        for lvl in range(len(self.levels)):
            a0, a1 = ends[lvl], ends[lvl + 1]                               # lo == lvl: weight 1 - w_hi
            b0, b1 = (ends[lvl - 1], ends[lvl]) if lvl > 0 else (0, 0)      # lo == lvl - 1: weight w_hi
            if a1 > a0:
                acc[a0:a1].addcmul_(self._sample_level(lvl, xs[a0:a1], ys[a0:a1]), (1 - wh[a0:a1])[:, None])
            if b1 > b0:
                acc[b0:b1].addcmul_(self._sample_level(lvl, xs[b0:b1], ys[b0:b1]), wh[b0:b1, None])
        return torch.empty_like(acc).index_copy_(0, order, acc)

    def _sample_level(self, lvl: int, x0: torch.Tensor, y0: torch.Tensor) -> torch.Tensor:
        tex = self.levels[lvl]
        k = 2 ** lvl
        # texel j of level l covers level-0 texels [k j, k j + k - 1]: centre at k j + (k - 1) / 2
        x = (x0 - (k - 1) / 2) / k + 1  # +1: the wrapped column on the left
        y = (y0 - (k - 1) / 2) / k
        H, W = tex.shape[2], tex.shape[3]
        grid = torch.stack([2 * x / (W - 1) - 1, 2 * y / (H - 1) - 1], dim=-1).view(1, 1, -1, 2)
        return F.grid_sample(tex, grid.to(tex.dtype), mode="bilinear", padding_mode="border",
                             align_corners=True)[0, :, 0].T
