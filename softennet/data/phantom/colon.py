"""Procedural colon geometry: a curved tube with haustral folds, stored as a dense arc-length table.

The tube is the set of points ``p`` whose distance ``rho`` from a smooth centreline ``c(s)``, measured
in the plane normal to the centreline at the projection ``s(p)``, equals the wall radius
``r(s, theta)``. The radius is a short Fourier series in the angle ``theta`` around the centreline
(measured from the parallel-transport normal ``N`` towards the binormal ``B``)::

    r(s, theta) = sum_k g_k(s) e_k(theta),   e = [1, cos 3theta, sin 3theta, cos theta, sin theta]

``g_0`` is the base radius minus the fold depth, ``g_1, g_2`` give the colon's rounded-triangular
cross-section, ``g_3, g_4`` make each haustral fold one-sided (semilunar). Everything is sampled
every ``ds`` cm of arc length into one ``(M, TABLE_WIDTH)`` float64 table; between samples the
tracer uses the first-order expansion around the nearest sample (``c_i + T_i * delta`` and
``g_i + g'_i * delta``). With trapezoid integration of the centreline that expansion is continuous
at the seams, so the surface is one fixed world surface whatever frame looks at it.

Units: cm and radians. All randomness comes from the ``numpy.random.Generator`` passed in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Table columns.
C = slice(0, 3)        # centreline position c(s) (cm)
T = slice(3, 6)        # unit tangent
N = slice(6, 9)        # parallel-transport normal
B = slice(9, 12)       # binormal, B = T x N  (so [N, B, T] is a right-handed frame)
G = slice(12, 17)      # radius Fourier coefficients g_k(s) (cm)
DG = slice(17, 22)     # their derivatives dg_k/ds (cm/cm)
K = slice(22, 24)      # curvature components (k1, k2): T' = k1 N + k2 B (1/cm)
TABLE_WIDTH = 24
N_HARMONICS = 5


@dataclass(frozen=True)
class ColonParams:
    """Shape parameters of one procedural colon (cm, radians)."""

    radius: float = 2.5              # nominal wall radius
    radius_wobble: float = 0.08      # relative slow variation of the base radius
    triangularity: float = 0.07      # relative amplitude of the cos(3 theta) cross-section term
    max_curvature: float = 0.08      # 1/cm: bound on |kappa| of the centreline (radius of curvature >= 12.5 cm)
    fold_spacing: tuple[float, float] = (2.5, 4.5)   # cm between haustral folds (uniform range)
    fold_depth: tuple[float, float] = (0.18, 0.34)   # constriction depth, relative to the radius
    fold_width: tuple[float, float] = (0.30, 0.45)   # Gaussian half-width of a fold along s (cm)
    fold_sidedness: float = 0.4      # share of the fold depth that varies with theta (semilunar folds)


@dataclass
class Colon:
    """A sampled colon: ``table[i]`` describes arc length ``s = i * ds``."""

    table: np.ndarray      # (M, TABLE_WIDTH) float64
    ds: float              # cm between samples
    params: ColonParams

    @property
    def length(self) -> float:
        return (self.table.shape[0] - 1) * self.ds

    def at(self, s: float) -> np.ndarray:
        """Table row at the sample nearest to ``s`` (cm)."""
        i = int(round(s / self.ds))
        if not 0 <= i < self.table.shape[0]:
            raise ValueError(f"s={s} outside the colon's [0, {self.length}] cm")
        return self.table[i]

    def radius(self, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Wall radius r(s, theta) (cm) at arbitrary s (nearest sample + first-order term)."""
        s = np.asarray(s, dtype=np.float64)
        i = np.clip(np.rint(s / self.ds).astype(np.int64), 0, self.table.shape[0] - 1)
        delta = s - i * self.ds
        g = self.table[i, G] + self.table[i, DG] * delta[..., None]
        return (g * fourier_basis(np.cos(theta), np.sin(theta))).sum(-1)

    def bounds(self, half_window: float = 2.0) -> np.ndarray:
        """(M, 3) upper bounds on derivatives of ``r(s, theta)`` over ``[s - half_window, s + half_window]`` cm.

        Columns ``[R_ss, R_st, R_tt]``: max ``|d2r/ds2|`` (1/cm), max ``|d2r/ds dtheta|`` (cm/cm) and max
        ``|d2r/dtheta2| + 2 |dr/dtheta|`` (cm) over theta and the window, from the Fourier coefficients
        (``|a cos kt + b sin kt| <= hypot(a, b)``), times 1.25 for the sampled model's seams. Cached per
        window. The plane march (:mod:`.march`) bounds the wall function's curvature along a ray with them.
        """
        cache = self.__dict__.setdefault("_bounds", {})
        if half_window not in cache:
            g, dg = self.table[:, G], self.table[:, DG]
            d2g = np.gradient(dg, self.ds, axis=0)
            h = np.hypot
            r_ss = np.abs(d2g[:, 0]) + h(d2g[:, 1], d2g[:, 2]) + h(d2g[:, 3], d2g[:, 4])
            r_st = 3 * h(dg[:, 1], dg[:, 2]) + h(dg[:, 3], dg[:, 4])
            r_tt = 15 * h(g[:, 1], g[:, 2]) + 3 * h(g[:, 3], g[:, 4])
            raw = np.stack([r_ss, r_st, r_tt], 1) * 1.25
            w = max(1, int(round(half_window / self.ds)))
            cache[half_window] = _running_max(raw, w)
        return cache[half_window]

    def min_radius_within(self, half_window: float) -> np.ndarray:
        """(M,) lower bound of the wall radius over theta and ``[s - half_window, s + half_window]`` (cm)."""
        w = max(1, int(round(half_window / self.ds)))
        return -_running_max(-self.min_radius()[:, None], w)[:, 0]

    def min_radius(self) -> np.ndarray:
        """(M,) lower bound of the radius over theta at each sample (cm)."""
        g = self.table[:, G]
        return g[:, 0] - np.hypot(g[:, 1], g[:, 2]) - np.hypot(g[:, 3], g[:, 4])


def _running_max(x: np.ndarray, w: int) -> np.ndarray:
    """(M, C) -> (M, C): max over rows ``[i - w, i + w]`` (clipped at the ends), by doubling."""
    out = x.copy()
    span = 0  # out[i] = max over [i - span, i + span]
    while span < w:
        k = min(span + 1, w - span)  # grow the window by k on each side
        shifted_lo = np.concatenate([np.repeat(out[:1], k, 0), out[:-k]]) if k < len(out) else np.repeat(out[:1], len(out), 0)
        shifted_hi = np.concatenate([out[k:], np.repeat(out[-1:], k, 0)]) if k < len(out) else np.repeat(out[-1:], len(out), 0)
        out = np.maximum(out, np.maximum(shifted_lo, shifted_hi))
        span += k
    return out


def fourier_basis(cos_t, sin_t):
    """Basis ``[1, cos 3t, sin 3t, cos t, sin t]`` stacked on the last axis (numpy or torch)."""
    cos3 = 4 * cos_t ** 3 - 3 * cos_t
    sin3 = 3 * sin_t - 4 * sin_t ** 3
    one = cos_t * 0 + 1
    stack = np.stack if isinstance(cos_t, np.ndarray) else _torch_stack
    return stack([one, cos3, sin3, cos_t, sin_t], -1)


def fourier_basis_dtheta(cos_t, sin_t):
    """d/dtheta of :func:`fourier_basis`: ``[0, -3 sin 3t, 3 cos 3t, -sin t, cos t]``."""
    cos3 = 4 * cos_t ** 3 - 3 * cos_t
    sin3 = 3 * sin_t - 4 * sin_t ** 3
    zero = cos_t * 0
    stack = np.stack if isinstance(cos_t, np.ndarray) else _torch_stack
    return stack([zero, -3 * sin3, 3 * cos3, -sin_t, cos_t], -1)


def _torch_stack(items, dim):
    import torch

    return torch.stack(items, dim)


def smooth_noise(rng: np.random.Generator, s: np.ndarray, wavelengths: tuple[float, float],
                 n_terms: int = 6) -> np.ndarray:
    """Smooth random function of ``s`` with unit peak amplitude: a sum of ``n_terms`` sinusoids.

    Wavelengths (cm) are drawn log-uniformly in ``wavelengths``; phases uniformly. The result is
    divided by its maximum absolute value so it lies in [-1, 1].
    """
    lo, hi = np.log(wavelengths[0]), np.log(wavelengths[1])
    lam = np.exp(rng.uniform(lo, hi, n_terms))
    phase = rng.uniform(0, 2 * np.pi, n_terms)
    amp = rng.uniform(0.5, 1.0, n_terms)
    out = (amp[:, None] * np.sin(2 * np.pi * s[None, :] / lam[:, None] + phase[:, None])).sum(0)
    return out / max(np.abs(out).max(), 1e-12)


def _rodrigues_batch(axis_angle: np.ndarray) -> np.ndarray:
    """(n, 3) axis * angle -> (n, 3, 3) rotation matrices."""
    angle = np.linalg.norm(axis_angle, axis=1)
    k = axis_angle / np.maximum(angle, 1e-300)[:, None]
    K = np.zeros((len(angle), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def centreline(rng: np.random.Generator, length: float, ds: float, max_curvature: float):
    """Random smooth centreline by parallel transport.

    The curvature vector ``(k1, k2)`` in the (N, B) frame is smooth noise with ``|kappa| <= max_curvature``;
    frames rotate by ``omega = k1 B - k2 N`` (so ``T' = k1 N + k2 B``, ``N' = -k1 T``, ``B' = -k2 T``)
    and positions follow the trapezoid rule. Returns ``c, T, N, B`` each (M, 3), M = length/ds + 1,
    starting at the origin heading along +z, and the curvature components ``k`` (M, 2).
    """
    m = int(round(length / ds)) + 1
    s = np.arange(m) * ds
    k1 = smooth_noise(rng, s, (10.0, 45.0))
    k2 = smooth_noise(rng, s, (10.0, 45.0))
    scale = max_curvature / max(np.hypot(k1, k2).max(), 1e-12)
    k1, k2 = k1 * scale, k2 * scale
    # In its own (N, B, T) frame the step rotation is about the body axis (-k2, k1, 0) (midpoint
    # curvature, second-order accurate); the world frame is the running product of those steps.
    kk1 = 0.5 * (k1[1:] + k1[:-1]) * ds
    kk2 = 0.5 * (k2[1:] + k2[:-1]) * ds
    steps = _rodrigues_batch(np.stack([-kk2, kk1, np.zeros_like(kk1)], -1))
    frames = np.empty((m, 3, 3))  # columns: N, B, T in world coordinates
    frames[0] = np.eye(3)
    F = frames[0]
    for i in range(1, m):
        F = F @ steps[i - 1]
        frames[i] = F
    Ns, Bs, Ts = frames[:, :, 0], frames[:, :, 1], frames[:, :, 2]
    c = np.zeros((m, 3))
    c[1:] = np.cumsum(0.5 * ds * (Ts[1:] + Ts[:-1]), axis=0)
    return c, Ts, Ns, Bs, np.stack([k1, k2], -1)


def make_colon(rng: np.random.Generator, length: float, params: ColonParams = ColonParams(),
               ds: float = 0.01) -> Colon:
    """Draw one colon of ``length`` cm from ``rng``; see the module docstring for the model."""
    if length <= 0 or ds <= 0:
        raise ValueError(f"length and ds must be positive, got length={length}, ds={ds}")
    c, Tv, Nv, Bv, kappa = centreline(rng, length, ds, params.max_curvature)
    m = c.shape[0]
    s = np.arange(m) * ds
    R0 = params.radius
    base = R0 * (1 + params.radius_wobble * smooth_noise(rng, s, (6.0, 30.0), 4))
    twist = np.pi * smooth_noise(rng, s, (20.0, 60.0), 3)  # orientation of the triangular section
    tri = params.triangularity * R0 * (1 + 0.3 * smooth_noise(rng, s, (8.0, 30.0), 3))

    # haustral folds: Gaussian constrictions along s, each one-sided towards its own angle psi
    centres = []
    pos = rng.uniform(0.5, 1.5)
    while pos < length + params.fold_spacing[1]:
        centres.append(pos)
        pos += rng.uniform(*params.fold_spacing)
    n_f = len(centres)
    centres = np.asarray(centres)
    depth = rng.uniform(*params.fold_depth, n_f) * R0
    width = rng.uniform(*params.fold_width, n_f)
    psi = rng.uniform(0, 2 * np.pi, n_f)
    bump = np.exp(-(((s[:, None] - centres[None, :]) / width[None, :]) ** 2)) * depth[None, :]  # (M, F)
    side = params.fold_sidedness
    fold_const = bump.sum(1) * (1 - side)
    fold_cos = -(bump * np.cos(psi)[None, :]).sum(1) * side
    fold_sin = -(bump * np.sin(psi)[None, :]).sum(1) * side

    g = np.stack([base - fold_const, tri * np.cos(3 * twist), tri * np.sin(3 * twist), fold_cos, fold_sin], -1)
    dg = np.gradient(g, ds, axis=0)
    table = np.concatenate([c, Tv, Nv, Bv, g, dg, kappa], axis=1)
    assert table.shape[1] == TABLE_WIDTH
    return Colon(table=table, ds=ds, params=params)
