"""Vectorised ray casting of the procedural colon (torch, all rays of a frame at once).

Rays start at the camera centre, which lies inside the tube. Along a ray ``p(z) = z * d`` (``d`` has
``d_z = 1``, so the march variable ``z`` is the z-depth) the wall function

    f(p) = r(s(p), theta(p)) - rho(p)        (> 0 inside the tube, cm)

is evaluated in tube coordinates: ``s(p)`` is the centreline projection, refined by one fixed-point
step per iteration (``s <- s_i + (p - c_i) . T_i`` around the nearest table sample ``i``; it
contracts at rate ``kappa * rho`` < 0.3), ``rho``/``theta`` are polar coordinates in the (N, B)
plane of that sample. The march takes Newton steps along the ray, bounded below by a
sphere-tracing step (``f / |grad f|``) and above by ``overstep`` times it, so it cannot jump far
past a wall it has not seen; the first sign change brackets the wall and Newton-bisection inside
the bracket pins it down to ``|f| < tol``.

Speed: the per-ray state lives in contiguous 1-D tensors (strided column access is many times
slower in eager torch on CPU), finished rays are dropped from the working set once a quarter of
them are done, and :func:`trace_image` first traces a 4x-subsampled grid and starts each full-
resolution ray just in front of the nearest wall its coarse neighbours saw (rays whose start
lands outside the tube restart from the camera).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from softennet.data.phantom import colon as _c

BIG = 1e9  # "no upper bracket yet" (finite, so arithmetic blends stay NaN-free)

# Rows of the structure-of-arrays window table (camera frame).
_TX, _TY, _TZ, _NX, _NY, _NZ, _BX, _BY, _BZ, _CT, _CN, _CB = range(12)
_G0 = 12   # g_0 .. g_4
_D0 = 17   # dg_0 .. dg_4
_K1, _K2 = 22, 23
_ROWS = 24
# An evaluation is exact (may end a ray) when its table sample is the nearest one.
_TRUST = 0.6
# Bound on the first-order model's error per squared offset from its sample (1/cm): fold
# curvature g''/2 (about 3.5 at the sharpest folds) plus centreline terms.
MODEL_ERR = 5.0


@dataclass
class Window:
    """The part of a colon a camera can see, in that camera's frame.

    rows: (24, M) float32: T (3), N (3), B (3), c.T, c.N, c.B, g (5), dg/ds (5), k1, k2 per sample.
    ds: sample spacing (cm); s0: arc length of sample 0 (cm); u_cam: the camera's position in
    sample units.
    """

    rows: torch.Tensor
    ds: float
    s0: float
    u_cam: float


def camera_window(colon: "_c.Colon", s_cam: float, R_c2w: np.ndarray, t_c2w: np.ndarray,
                  behind: float = 4.0, ahead: float = 45.0) -> Window:
    """Table samples within ``[s_cam - behind, s_cam + ahead]`` cm, in the camera frame.

    Args:
        colon: the colon.
        s_cam: arc length of the camera's nearest centreline point (cm).
        R_c2w: (3, 3) camera-to-world rotation; t_c2w: (3,) camera centre in world (cm).
    """
    ds = colon.ds
    i0 = max(0, int(np.floor((s_cam - behind) / ds)))
    i1 = min(colon.table.shape[0], int(np.ceil((s_cam + ahead) / ds)) + 1)
    win = colon.table[i0:i1]
    Rw2c = np.asarray(R_c2w, dtype=np.float64).T
    c = (win[:, _c.C] - t_c2w) @ Rw2c.T
    Tv, Nv, Bv = (win[:, sl] @ Rw2c.T for sl in (_c.T, _c.N, _c.B))
    dots = [(c * v).sum(1, keepdims=True) for v in (Tv, Nv, Bv)]
    rows = np.concatenate([Tv, Nv, Bv, *dots, win[:, _c.G], win[:, _c.DG], win[:, _c.K]], axis=1).T
    return Window(rows=torch.from_numpy(np.ascontiguousarray(rows, dtype=np.float32)), ds=ds,
                  s0=i0 * ds, u_cam=(s_cam - i0 * ds) / ds)


@dataclass
class Hits:
    """Per-ray result of :func:`trace` (N rays).

    depth: (N,) z-depth of the hit (cm); ``inf`` where no wall was met before ``z_far``.
    s: (N,) arc length of the hit (cm, along the colon); cos_t, sin_t: (N,) its angle around the
    centreline; rho: (N,) its distance from the centreline (cm);
    normal: (N, 3) unit surface normal in camera coordinates, pointing into the lumen;
    hit: (N,) bool; ray_evals: wall-function evaluations summed over rays (a cost measure).
    """

    depth: torch.Tensor
    s: torch.Tensor
    cos_t: torch.Tensor
    sin_t: torch.Tensor
    rho: torch.Tensor
    normal: torch.Tensor
    hit: torch.Tensor
    ray_evals: int


class _Local:
    """Wall function and its derivatives at ``z * d`` for a batch of rays (all 1-D, length n).

    ``u`` is the centreline guess (sample units). The evaluation uses the nearest sample ``i`` to
    it and the first-order expansion around ``i``; ``u_proj`` is the Newton-refined projection of
    the point (``delta / (1 - k1 x - k2 y)``) and ``du_dz`` its derivative along the ray, used to
    predict the guess at the next point.
    """

    __slots__ = ("f", "fz", "grad", "u_proj", "du_dz", "trusted", "delta", "rho", "cos", "sin", "r_s", "r_t", "G")

    def __init__(self, win: Window, dx, dy, z, u, derivatives: bool = True):
        M = win.rows.shape[1]
        i = u.round().clamp_(0, M - 1).long()
        G = win.rows.index_select(1, i)
        dT = torch.addcmul(torch.addcmul(G[_TZ], dx, G[_TX]), dy, G[_TY])
        dN = torch.addcmul(torch.addcmul(G[_NZ], dx, G[_NX]), dy, G[_NY])
        dB = torch.addcmul(torch.addcmul(G[_BZ], dx, G[_BX]), dy, G[_BY])
        delta = z * dT - G[_CT]
        x = z * dN - G[_CN]
        y = z * dB - G[_CB]
        rho = torch.sqrt(torch.addcmul(x * x, y, y)).clamp_min_(1e-6)
        c, s = x / rho, y / rho
        c2 = c * c
        c3 = c * (4 * c2 - 3)
        s3 = s * (4 * c2 - 1)  # sin 3t = sin t (3 - 4 sin^2 t)
        g = [torch.addcmul(G[_G0 + k], G[_D0 + k], delta) for k in range(5)]
        r = torch.addcmul(torch.addcmul(torch.addcmul(torch.addcmul(g[0], g[1], c3), g[2], s3), g[3], c), g[4], s)
        self.f = r - rho
        # d/ds of (p - c(s)) . T(s) is -(1 - k1 x - k2 y): Newton step for the projection
        jac = (1 - G[_K1] * x - G[_K2] * y).clamp_min_(0.2)
        self.u_proj = i.to(z.dtype) + delta / (jac * win.ds)
        self.du_dz = dT / (jac * win.ds)
        self.trusted = delta.abs() <= _TRUST * win.ds
        self.delta = delta
        self.rho, self.cos, self.sin, self.G = rho, c, s, G
        if not derivatives:
            return
        r_s = torch.addcmul(torch.addcmul(torch.addcmul(torch.addcmul(G[_D0], G[_D0 + 1], c3), G[_D0 + 2], s3),
                                          G[_D0 + 3], c), G[_D0 + 4], s)
        r_t = 3 * (g[2] * c3 - g[1] * s3) + g[4] * c - g[3] * s
        # df/dz = grad f . d with grad f = r_s T / jac + (r_t / rho) e_theta - e_rho
        e_rho_d = c * dN + s * dB
        e_theta_d = c * dB - s * dN
        self.fz = r_s * self.du_dz * win.ds + (r_t / rho) * e_theta_d - e_rho_d
        self.grad = torch.sqrt(1 + r_s * r_s + (r_t / rho.clamp_min(0.5)) ** 2)
        self.r_s, self.r_t = r_s, r_t


def trace(win: Window, dirs: torch.Tensor, z_far: float, z0: torch.Tensor | None = None,
          u_start: torch.Tensor | None = None, cone: torch.Tensor | None = None, tol: float = 2e-5,
          safety: float = 0.9, overstep: float = 1.0, min_step: float = 0.02, max_iter: int = 200) -> Hits:
    """Cast rays from the camera centre against the wall of a camera-frame window.

    Args:
        win: :class:`Window` from :func:`camera_window`.
        dirs: (N, 3) ray directions with ``d_z == 1`` (camera frame).
        z_far: give up beyond this z-depth (cm): such rays are misses.
        z0: optional (N,) start depth per ray, known to lie in front of the first wall (a start
            that lands outside the tube is detected and restarted from the camera).
        u_start: optional (N,) centreline guess at ``z0`` (sample units).
        cone: optional (N,) tangent of a cone's half-angle around each ray. The wall is then
            inflated by ``1.5 |grad f|`` times the cone radius, and ``depth`` is the last point
            found inside the inflated wall: a safe start for every ray within the cone.
        tol: convergence threshold on ``|f|`` (cm) and on the bracket width (relative).
        safety: fraction of the sphere-tracing bound ``f / |grad f|`` that is always safe to take.
        overstep: largest step as a multiple of that bound (Newton steps are clipped to it).
        min_step: smallest march step (cm), so rays grazing the wall do not crawl.
        max_iter: iteration cap; rays still searching then are misses.
    """
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"dirs must have shape (N, 3), got {tuple(dirs.shape)}")
    n = dirs.shape[0]
    dt = win.rows.dtype
    dx = dirs[:, 0].to(dt).contiguous()
    dy = dirs[:, 1].to(dt).contiguous()
    dnorm = torch.sqrt(1 + dx * dx + dy * dy)
    z = torch.zeros(n, dtype=dt) if z0 is None else z0.to(dt).clone()
    u = torch.full((n,), float(win.u_cam), dtype=dt) if u_start is None else u_start.to(dt).clone()
    if z0 is not None:
        # settle the centreline coordinate at the start point, then restart rays that begin outside
        for _ in range(3):
            u = _Local(win, dx, dy, z, u, derivatives=False).u_proj
        loc = _Local(win, dx, dy, z, u, derivatives=False)
        bad = (loc.f <= 0) | ~loc.trusted
        if bool(bad.any()):
            z = torch.where(bad, torch.zeros_like(z), z)
            u = torch.where(bad, torch.full_like(u, float(win.u_cam)), u)
    z_lo = z.clone()
    z_hi = torch.full((n,), BIG, dtype=dt)
    idx = torch.arange(n)
    out_z = torch.full((n,), float("inf"), dtype=dt)
    out_u = torch.zeros(n, dtype=dt)
    evals = 0
    kcone = torch.zeros(n, dtype=dt) if cone is None else 1.5 * cone.to(dt) * dnorm
    state = [dx, dy, dnorm, z, u, z_lo, z_hi, idx, kcone]
    for _ in range(max_iter):
        dx, dy, dnorm, z, u, z_lo, z_hi, idx, kcone = state
        loc = _Local(win, dx, dy, z, u)
        evals += z.numel()
        f, fz = loc.f, loc.fz
        if cone is not None:
            k = kcone * loc.grad
            f = f - k * z
            fz = fz - k
        # The first-order model around sample i is off by up to ~MODEL_ERR * delta^2: its sign
        # is believed only beyond that; an unsure point is re-evaluated with the refined guess.
        exact = loc.trusted
        sure = exact | (f.abs() > MODEL_ERR * loc.delta * loc.delta)
        inside = f > 0
        z_lo = torch.where(inside & sure, z, z_lo)
        z_hi = torch.where(~inside & sure, z, z_hi)
        bracketed = z_hi < BIG
        ok = exact
        converged = ok & ((f.abs() < tol) | (bracketed & (z_hi - z_lo <= tol * (1 + z_lo))))
        escaped = ~bracketed & (z >= z_far) & inside
        done = converged | escaped
        # next point: Newton, kept between the sphere bound and overstep times it while marching,
        # and inside the bracket (else bisection) once bracketed
        sphere = safety * f.clamp_min(0) / (dnorm * loc.grad)
        newton = -f / torch.where(fz < 0, fz, torch.full_like(f, -1e-12))
        # a floor on the step keeps grazing rays (f ~ 0 for a long stretch) moving; an overshoot
        # is caught by the bracket, only a sliver thinner than the floor could be stepped over
        stride = torch.minimum(torch.maximum(newton, sphere), overstep * sphere).clamp_min_(min_step)
        march = (z + stride).clamp_max_(z_far)
        z_nt = z - f / torch.where(fz.abs() > 1e-12, fz, torch.full_like(f, -1e-12))
        in_br = (z_nt > z_lo) & (z_nt < z_hi)
        inner = torch.where(in_br, z_nt, 0.5 * (z_lo + z_hi))
        step = torch.where(bracketed, inner, march)
        step = torch.where(sure, step, z)
        z_new = torch.where(done, z, step)
        u = loc.u_proj + loc.du_dz * (z_new - z)
        z = z_new
        state = [dx, dy, dnorm, z, u, z_lo, z_hi, idx, kcone]
        # finished rays stay put (z frozen); drop them once they are a quarter of the working set
        n_done = int(done.sum())
        res = z if cone is None else torch.where(escaped, z, z_lo)
        hit = converged if cone is None else done
        if n_done == z.numel():
            _store(out_z, out_u, idx, res, u, hit)
            state = None
            break
        if n_done >= max(z.numel() // 4, 1):
            fin = done.nonzero().squeeze(1)
            _store(out_z, out_u, idx[fin], res[fin], u[fin], hit[fin])
            keep = (~done).nonzero().squeeze(1)
            state = [t.index_select(0, keep) for t in state]
    if state is not None:  # iteration cap: whatever converged counts, the rest are misses
        dx, dy, dnorm, z, u, z_lo, z_hi, idx, kcone = state
        if cone is not None:
            _store(out_z, out_u, idx, z_lo, u, torch.ones_like(z_lo, dtype=torch.bool))
            return _finish(win, dirs.to(dt), out_z, out_u, evals)
        loc = _Local(win, dx, dy, z, u, derivatives=False)
        conv = (loc.f.abs() < 10 * tol) | ((z_hi < BIG) & (z_hi - z_lo <= 10 * tol * (1 + z_lo)))
        _store(out_z, out_u, idx, z, loc.u_proj, conv)
    return _finish(win, dirs.to(dt), out_z, out_u, evals)


def _store(out_z, out_u, idx, z, u, hit):
    out_z[idx] = torch.where(hit, z, torch.full_like(z, float("inf")))
    out_u[idx] = u


def _finish(win: Window, dirs, z, u, evals) -> Hits:
    """Surface attributes (angle, radius, inward normal) at the hits."""
    hit = torch.isfinite(z)
    zz = torch.where(hit, z, torch.zeros_like(z))
    dx, dy = dirs[:, 0].contiguous(), dirs[:, 1].contiguous()
    loc = _Local(win, dx, dy, zz, u)
    G, c, s = loc.G, loc.cos, loc.sin
    Tv = G[_TX:_TZ + 1].T
    Nv = G[_NX:_NZ + 1].T
    Bv = G[_BX:_BZ + 1].T
    e_rho = Nv * c[:, None] + Bv * s[:, None]
    e_theta = Bv * c[:, None] - Nv * s[:, None]
    # grad(r - rho) points into the lumen: that is the shading normal
    inward = Tv * loc.r_s[:, None] + e_theta * (loc.r_t / loc.rho)[:, None] - e_rho
    normal = inward / inward.norm(dim=1, keepdim=True).clamp_min(1e-12)
    s_abs = win.s0 + loc.u_proj * win.ds
    return Hits(depth=z, s=s_abs, cos_t=c, sin_t=s, rho=loc.rho, normal=normal, hit=hit, ray_evals=evals)


def trace_image(win: Window, rays: torch.Tensor, valid: torch.Tensor, H: int, W: int, z_far: float,
                coarse: int = 4, **kw) -> Hits:
    """Trace all pixels of an (H, W) image, coarse-to-fine.

    Args:
        rays: (H*W, 3) per-pixel rays with ``z == 1`` (row-major); valid: (H*W,) bool.
        coarse: tile size of the cone pass (1, or a size that does not divide H and W, disables it):
            one cone per tile is marched against the inflated wall, and the tile's rays start
            where their cone stopped.
    """
    if coarse <= 1 or H % coarse or W % coarse:
        hits = trace(win, rays, z_far, **kw)
    else:
        # one cone per coarse x coarse tile, around the mean direction of the tile's rays
        h, w, k = H // coarse, W // coarse, coarse
        unit = rays / rays.norm(dim=1, keepdim=True)
        tiles = unit.view(h, k, w, k, 3).permute(0, 2, 1, 3, 4).reshape(h * w, k * k, 3)
        axis = tiles.mean(1)
        axis = axis / axis.norm(dim=1, keepdim=True)
        cos_max = (tiles * axis[:, None, :]).sum(-1).min(1).values.clamp(-1, 1)
        tan_half = torch.sqrt(1 - cos_max ** 2) / cos_max.clamp_min(1e-3)
        axis_z1 = axis / axis[:, 2:3].clamp_min(1e-6)
        cone_hits = trace(win, axis_z1, z_far, cone=tan_half, **kw)
        # the cone's safe ray length, carried to every ray of its tile
        axis_len = cone_hits.depth * axis_z1.norm(dim=1)
        per_tile = lambda t: t.view(h, 1, w, 1).expand(h, k, w, k).reshape(-1)
        ray_len = rays.norm(dim=1)
        z0 = (per_tile(axis_len) / ray_len).clamp_max(z_far)
        u0 = per_tile((cone_hits.s - win.s0) / win.ds)
        hits = trace(win, rays, z_far, z0=z0, u_start=u0, **kw)
        hits.ray_evals += cone_hits.ray_evals
    inv = ~valid
    if bool(inv.any()):
        hits.depth = torch.where(inv, torch.full_like(hits.depth, float("inf")), hits.depth)
        hits.hit = hits.hit & valid
    return hits
