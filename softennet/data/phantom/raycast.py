"""Camera-frame windows of the colon table, and the z-march: ray casting along the z-depth.

The renderer traces with :mod:`.march` (plane march); the z-march here is its fallback for rays that
meet the centreline's normal planes edge-on, and an independent second tracer for the tests.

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
them are done, several frames are traced in one batch (each ray indexes its own frame's part of
a stacked :class:`Window`), and :func:`trace_image` first marches one cone per 4x4 pixel tile
against the wall inflated by the cone's radius, then starts each pixel's ray where its cone
stopped (a start that lands outside the tube falls back to the camera centre). Plain rays from
the camera with Newton steps larger than the sphere bound were seen to tunnel through thin fold
tips; the cone start keeps full-resolution rays short without that risk.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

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
    """The part of a colon each of B cameras can see, in that camera's frame, stacked.

    rows: (24, M) float32, the frames' samples one after another: T (3), N (3), B (3), c.T, c.N,
    c.B, g (5), dg/ds (5), k1, k2 per sample. Frame ``b`` owns columns ``base[b] .. base[b] +
    count[b] - 1``; sample ``base[b] + j`` is at arc length ``s0[b] + j * ds``. ``u_cam[b]`` is
    camera ``b``'s centreline position in column units. ds: sample spacing (cm).
    """

    rows: torch.Tensor
    ds: float
    s0: torch.Tensor      # (B,) float64
    u_cam: torch.Tensor   # (B,) float32
    base: torch.Tensor    # (B,) int64
    count: torch.Tensor   # (B,) int64

    @property
    def batch(self) -> int:
        return int(self.base.shape[0])


def stack_windows(wins: list[Window]) -> Window:
    """One :class:`Window` holding several frames' windows (rays pick theirs by frame index)."""
    if not wins:
        raise ValueError("stack_windows: no windows")
    counts = torch.cat([w.count for w in wins])
    base = torch.cumsum(counts, 0) - counts
    u_cam = torch.cat([w.u_cam - w.base.to(w.u_cam.dtype) for w in wins]) + base.to(torch.float32)
    return Window(rows=torch.cat([w.rows for w in wins], dim=1), ds=wins[0].ds,
                  s0=torch.cat([w.s0 for w in wins]), u_cam=u_cam, base=base, count=counts)


def camera_window(colon: "_c.Colon", s_cam: float, R_c2w: np.ndarray, t_c2w: np.ndarray,
                  behind: float = 4.0, ahead: float = 45.0, extra: np.ndarray | None = None) -> Window:
    """Table samples within ``[s_cam - behind, s_cam + ahead]`` cm, in the camera frame (B = 1).

    Args:
        colon: the colon.
        s_cam: arc length of the camera's nearest centreline point (cm).
        R_c2w: (3, 3) camera-to-world rotation; t_c2w: (3,) camera centre in world (cm).
        extra: optional (M_colon, k) frame-independent per-sample columns appended as rows 24.. (the
            plane march's bounds).
    """
    ds = colon.ds
    i0 = max(0, int(np.floor((s_cam - behind) / ds)))
    i1 = min(colon.table.shape[0], int(np.ceil((s_cam + ahead) / ds)) + 1)
    static, frames = _static_rows(colon, extra)
    vecs = frames[i0:i1].copy()  # (M, 4, 3): c, T, N, B in world coordinates
    vecs[:, 0] -= t_c2w
    # ... in camera coordinates (x_cam = R^T x_world): one (4M, 3) @ (3, 3) product
    vecs = (vecs.reshape(-1, 3) @ np.asarray(R_c2w, dtype=np.float64)).reshape(-1, 4, 3)
    rows = np.empty((12 + static.shape[0], i1 - i0), dtype=np.float32)
    rows[0:9] = vecs[:, 1:].reshape(-1, 9).T
    rows[9:12] = np.einsum("mj,mkj->km", vecs[:, 0], vecs[:, 1:])  # c.T, c.N, c.B
    rows[12:] = static[:, i0:i1]
    return Window(rows=torch.from_numpy(rows), ds=ds,
                  s0=torch.tensor([i0 * ds], dtype=torch.float64),
                  u_cam=torch.tensor([(s_cam - i0 * ds) / ds], dtype=torch.float32),
                  base=torch.zeros(1, dtype=torch.long), count=torch.tensor([i1 - i0]))


def _static_rows(colon: "_c.Colon", extra: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Per-colon constants, cached: (12 + k, M_colon) float32 frame-independent rows (g, dg/ds, k1, k2,
    then ``extra``) and the (M_colon, 4, 3) float64 centreline points and frames ``c, T, N, B``."""
    cache = colon.__dict__.setdefault("_static_rows", {})
    key = None if extra is None else id(extra)
    if key not in cache:
        t = colon.table
        cols = [t[:, _c.G], t[:, _c.DG], t[:, _c.K]] + ([] if extra is None else [extra])
        rows = np.ascontiguousarray(np.concatenate(cols, axis=1).T, dtype=np.float32)
        frames = np.ascontiguousarray(np.stack([t[:, _c.C], t[:, _c.T], t[:, _c.N], t[:, _c.B]], 1))
        cache.clear()  # one extra array per colon at a time (the renderer's bounds)
        cache[key] = (rows, frames, extra)  # holding extra keeps its id() from being reused
    return cache[key][0], cache[key][1]


@dataclass
class Hits:
    """Per-ray result of :func:`trace` (N rays).

    depth: (N,) z-depth of the hit (cm); ``inf`` where no wall was met before ``z_far``.
    s: (N,) arc length of the hit (cm, along the colon); cos_t, sin_t: (N,) its angle around the
    centreline; rho: (N,) its distance from the centreline (cm);
    normal: (N, 3) unit surface normal in camera coordinates, pointing into the lumen;
    hit: (N,) bool; u: (N,) the hit's window column (float); ray_evals: wall-function
    evaluations summed over rays (a cost measure).
    """

    depth: torch.Tensor
    s: torch.Tensor
    cos_t: torch.Tensor
    sin_t: torch.Tensor
    rho: torch.Tensor
    normal: torch.Tensor
    hit: torch.Tensor
    u: torch.Tensor
    ray_evals: int


class _Local:
    """Wall function and its derivatives at ``z * d`` for a batch of rays (all 1-D, length n).

    ``u`` is the centreline guess (window column units, kept within the ray's frame ``[lo, hi]``). The evaluation uses the nearest sample ``i`` to
    it and the first-order expansion around ``i``; ``u_proj`` is the Newton-refined projection of
    the point (``delta / (1 - k1 x - k2 y)``) and ``du_dz`` its derivative along the ray, used to
    predict the guess at the next point.
    """

    __slots__ = ("f", "fz", "grad", "u_proj", "du_dz", "trusted", "delta", "rho", "cos", "sin", "r_s", "r_t", "G",
                 "jac")

    def __init__(self, win: Window, dx, dy, z, u, lo, hi, derivatives: bool = True):
        i = torch.minimum(torch.maximum(u.round(), lo), hi).long()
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
        self.jac = jac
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


class _Rays:
    """Working set of the z-march: 1-D tensors over the rays still searching (all length n).

    dx, dy: direction (``d_z = 1``); dnorm: ``|d|``; z: current depth (cm); u: centreline guess
    (window columns); z_lo / z_hi: the bracket (``z_hi = BIG`` until the wall is seen); idx: each
    ray's position in the output; kcone: cone inflation factor (0 for plain rays); lo, hi: the
    ray's frame's first and last window column.
    """

    __slots__ = ("dx", "dy", "dnorm", "z", "u", "z_lo", "z_hi", "idx", "kcone", "lo", "hi")

    def __init__(self, **fields):
        for name in self.__slots__:
            setattr(self, name, fields[name])

    def __len__(self) -> int:
        return self.z.numel()

    def select(self, keep: torch.Tensor) -> "_Rays":
        """The rays at positions ``keep`` (int64)."""
        return _Rays(**{name: getattr(self, name).index_select(0, keep) for name in self.__slots__})


def _start_rays(win: Window, dirs: torch.Tensor, frame: torch.Tensor, z0, u_start, cone) -> _Rays:
    """The z-march's initial working set: every ray at the camera, or at ``z0`` with the centreline
    coordinate settled there (rays whose start lies outside the tube restart from the camera)."""
    n = dirs.shape[0]
    dt = win.rows.dtype
    dx = dirs[:, 0].to(dt).contiguous()
    dy = dirs[:, 1].to(dt).contiguous()
    dnorm = torch.sqrt(1 + dx * dx + dy * dy)
    lo = win.base.to(dt).index_select(0, frame)
    hi = (win.base + win.count - 1).to(dt).index_select(0, frame)
    u_cam = win.u_cam.to(dt).index_select(0, frame)
    z = torch.zeros(n, dtype=dt) if z0 is None else z0.to(dt).clone()
    u = u_cam.clone() if u_start is None else u_start.to(dt).clone()
    if z0 is not None:
        u = _Local(win, dx, dy, z, u, lo, hi, derivatives=False).u_proj
        loc = _Local(win, dx, dy, z, u, lo, hi, derivatives=False)
        u = loc.u_proj
        bad = (loc.f <= 0) | ~loc.trusted
        if bool(bad.any()):
            z = torch.where(bad, torch.zeros_like(z), z)
            u = torch.where(bad, u_cam, u)
    kcone = torch.zeros(n, dtype=dt) if cone is None else 1.5 * cone.to(dt) * dnorm
    return _Rays(dx=dx, dy=dy, dnorm=dnorm, z=z, u=u, z_lo=z.clone(), z_hi=torch.full((n,), BIG, dtype=dt),
                 idx=torch.arange(n), kcone=kcone, lo=lo, hi=hi)


def _z_step(win: Window, rays: _Rays, is_cone: bool, z_far: float, tol: float, safety: float,
            overstep: float, min_step: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One z-march iteration: updates the bracket and moves every unfinished ray to its next point
    (in place). Returns (n,) bool masks ``(done, converged, escaped)``; finished rays stay put."""
    z, z_lo, z_hi = rays.z, rays.z_lo, rays.z_hi
    loc = _Local(win, rays.dx, rays.dy, z, rays.u, rays.lo, rays.hi)
    f, fz = loc.f, loc.fz
    if is_cone:
        k = rays.kcone * loc.grad
        f = f - k * z
        fz = fz - k
    # The first-order model around sample i is off by up to ~MODEL_ERR * delta^2: its sign
    # is believed only beyond that; an unsure point is re-evaluated with the refined guess.
    exact = loc.trusted
    sure = exact | (f.abs() > MODEL_ERR * loc.delta * loc.delta)
    inside = f > 0
    z_lo = rays.z_lo = torch.where(inside & sure, z, z_lo)
    z_hi = rays.z_hi = torch.where(~inside & sure, z, z_hi)
    bracketed = z_hi < BIG
    converged = exact & ((f.abs() < tol) | (bracketed & (z_hi - z_lo <= tol * (1 + z_lo))))
    escaped = ~bracketed & (z >= z_far) & inside
    done = converged | escaped
    # next point: Newton, kept between the sphere bound and overstep times it while marching,
    # and inside the bracket (else bisection) once bracketed
    sphere = safety * f.clamp_min(0) / (rays.dnorm * loc.grad)
    newton = -f / torch.where(fz < 0, fz, torch.full_like(f, -1e-12))
    # a floor on the step keeps grazing rays (f ~ 0 for a long stretch) moving; an overshoot
    # is caught by the bracket, only a sliver thinner than the floor could be stepped over
    stride = torch.minimum(torch.maximum(newton, sphere), overstep * sphere).clamp_min_(min_step)
    ahead = (z + stride).clamp_max_(z_far)
    z_nt = z - f / torch.where(fz.abs() > 1e-12, fz, torch.full_like(f, -1e-12))
    in_br = (z_nt > z_lo) & (z_nt < z_hi)
    inner = torch.where(in_br, z_nt, 0.5 * (z_lo + z_hi))
    step = torch.where(bracketed, inner, ahead)
    step = torch.where(sure, step, z)
    z_new = torch.where(done, z, step)
    rays.u = loc.u_proj + loc.du_dz * (z_new - z)
    rays.z = z_new
    return done, converged, escaped


def trace(win: Window, dirs: torch.Tensor, z_far: float, frame: torch.Tensor | None = None,
          z0: torch.Tensor | None = None, u_start: torch.Tensor | None = None,
          cone: torch.Tensor | None = None, tol: float = 2e-5,
          safety: float = 0.9, overstep: float = 1.0, min_step: float = 0.02, max_iter: int = 200) -> Hits:
    """Cast rays from the camera centre against the wall of a camera-frame window.

    Args:
        win: :class:`Window` from :func:`camera_window`.
        dirs: (N, 3) ray directions with ``d_z == 1`` (camera frame).
        frame: (N,) int64 index of each ray's frame in ``win`` (default: all 0).
        z_far: give up beyond this z-depth (cm): such rays are misses.
        z0: optional (N,) start depth per ray, known to lie in front of the first wall (a start
            that lands outside the tube is detected and restarted from the camera).
        u_start: optional (N,) centreline guess at ``z0`` (window column units).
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
    frame = torch.zeros(n, dtype=torch.long) if frame is None else frame
    rays = _start_rays(win, dirs, frame, z0, u_start, cone)
    out_z = torch.full((n,), float("inf"), dtype=dt)
    out_u = torch.zeros(n, dtype=dt)
    evals = 0
    for _ in range(max_iter):
        evals += len(rays)
        done, converged, escaped = _z_step(win, rays, cone is not None, z_far, tol, safety, overstep, min_step)
        # finished rays stay put (z frozen); drop them once they are a quarter of the working set
        n_done = int(done.sum())
        res = rays.z if cone is None else torch.where(escaped, rays.z, rays.z_lo)
        hit = converged if cone is None else done
        if n_done == len(rays):
            _store(out_z, out_u, rays.idx, res, rays.u, hit)
            rays = None
            break
        if n_done >= max(len(rays) // 4, 1):
            fin = done.nonzero().squeeze(1)
            _store(out_z, out_u, rays.idx[fin], res[fin], rays.u[fin], hit[fin])
            rays = rays.select((~done).nonzero().squeeze(1))
    if rays is not None:
        _give_up(win, rays, cone is not None, tol, out_z, out_u)
    return _finish(win, dirs.to(dt), frame, out_z, out_u, evals)


def _give_up(win: Window, rays: _Rays, is_cone: bool, tol: float, out_z, out_u) -> None:
    """At the iteration cap: a cone keeps its last safe depth; a ray counts as a hit if it has
    (nearly: 10 ``tol``) converged, else it is a miss."""
    if is_cone:
        _store(out_z, out_u, rays.idx, rays.z_lo, rays.u, torch.ones_like(rays.z_lo, dtype=torch.bool))
        return
    z, z_lo, z_hi = rays.z, rays.z_lo, rays.z_hi
    loc = _Local(win, rays.dx, rays.dy, z, rays.u, rays.lo, rays.hi, derivatives=False)
    conv = (loc.f.abs() < 10 * tol) | ((z_hi < BIG) & (z_hi - z_lo <= 10 * tol * (1 + z_lo)))
    _store(out_z, out_u, rays.idx, z, loc.u_proj, conv)


def _store(out_z, out_u, idx, z, u, hit):
    out_z[idx] = torch.where(hit, z, torch.full_like(z, float("inf")))
    out_u[idx] = u


def _finish(win: Window, dirs, frame, z, u, evals) -> Hits:
    """Surface attributes (angle, radius, inward normal) at the hits."""
    hit = torch.isfinite(z)
    zz = torch.where(hit, z, torch.zeros_like(z))
    dx, dy = dirs[:, 0].contiguous(), dirs[:, 1].contiguous()
    lo = win.base.to(z.dtype).index_select(0, frame)
    hi = (win.base + win.count - 1).to(z.dtype).index_select(0, frame)
    loc = _Local(win, dx, dy, zz, u, lo, hi)
    G, c, s = loc.G, loc.cos, loc.sin
    Tv = G[_TX:_TZ + 1].T
    Nv = G[_NX:_NZ + 1].T
    Bv = G[_BX:_BZ + 1].T
    e_rho = Nv * c[:, None] + Bv * s[:, None]
    e_theta = Bv * c[:, None] - Nv * s[:, None]
    # grad(r - rho) = T r_s / jac + e_theta r_t / rho - e_rho points into the lumen: the shading normal
    inward = Tv * (loc.r_s / loc.jac)[:, None] + e_theta * (loc.r_t / loc.rho)[:, None] - e_rho
    normal = inward / torch.sqrt((inward * inward).sum(1, keepdim=True)).clamp_min(1e-12)
    s_abs = win.s0.index_select(0, frame) + (loc.u_proj.double() - lo.double()) * win.ds
    return Hits(depth=z, s=s_abs.to(z.dtype), cos_t=c, sin_t=s, rho=loc.rho, normal=normal, hit=hit,
                u=loc.u_proj, ray_evals=evals)


class RayGrid:
    """Per-pixel rays of an (H, W) camera and what the cone pass needs, computed once.

    rays: (H*W, 3) with ``z == 1`` (row-major); valid: (H*W,) bool; ray_len: (H*W,) |ray|.
    With ``coarse`` dividing H and W, the image is cut into coarse x coarse tiles and each tile
    gets a cone: ``axes`` (tiles, 3) with ``z == 1`` around the mean direction of its rays and
    ``tan_half`` (tiles,) the tangent of the half-angle that contains them all.
    """

    def __init__(self, rays: torch.Tensor, valid: torch.Tensor, H: int, W: int, coarse: int = 4):
        if rays.shape != (H * W, 3):
            raise ValueError(f"rays must have shape ({H * W}, 3) for a {H}x{W} image, got {tuple(rays.shape)}")
        self.rays, self.valid, self.H, self.W = rays.contiguous(), valid, H, W
        self.ray_len = rays.norm(dim=1)
        self.coarse = coarse if coarse > 1 and H % coarse == 0 and W % coarse == 0 else 1
        if self.coarse > 1:
            h, w, k = H // coarse, W // coarse, coarse
            unit = rays / self.ray_len[:, None]
            tiles = unit.view(h, k, w, k, 3).permute(0, 2, 1, 3, 4).reshape(h * w, k * k, 3)
            axis = tiles.mean(1)
            axis = axis / axis.norm(dim=1, keepdim=True)
            cos_max = (tiles * axis[:, None, :]).sum(-1).min(1).values.clamp(-1, 1)
            self.tan_half = torch.sqrt(1 - cos_max ** 2) / cos_max.clamp_min(1e-3)
            self.axes = (axis / axis[:, 2:3].clamp_min(1e-6)).contiguous()

    def per_tile(self, t: torch.Tensor) -> torch.Tensor:
        """(B * tiles,) -> (B * H * W,): each pixel takes its tile's value."""
        h, w, k = self.H // self.coarse, self.W // self.coarse, self.coarse
        B = t.numel() // (h * w)
        return t.view(B, h, 1, w, 1).expand(B, h, k, w, k).reshape(-1)


def trace_image(win: Window, grid: RayGrid, z_far: float, fine_overstep: float = 1.0, **kw) -> Hits:
    """Trace every pixel of every frame in ``win`` (B frames, same camera), coarse-to-fine.

    A cone per tile of ``grid`` is first marched against the wall inflated by the cone's radius;
    each full-resolution ray then starts where its tile's cone stopped (at the same distance from
    the camera), which is in front of its first wall. Results are ordered frame-major,
    ``(B * H * W,)``; invalid pixels are misses.
    """
    B, HW = win.batch, grid.H * grid.W
    frames = torch.arange(B).repeat_interleave(HW)
    rays = grid.rays.repeat(B, 1)
    if grid.coarse == 1:
        hits = trace(win, rays, z_far, frame=frames, **kw)
    else:
        ntile = grid.axes.shape[0]
        cone_frames = torch.arange(B).repeat_interleave(ntile)
        axes = grid.axes.repeat(B, 1)
        cone = trace(win, axes, z_far, frame=cone_frames, cone=grid.tan_half.repeat(B), **kw)
        axis_len = cone.depth * axes.norm(dim=1)
        z0 = (grid.per_tile(axis_len) / grid.ray_len.repeat(B)).clamp_max(z_far)
        u0 = grid.per_tile(cone.u)
        hits = trace(win, rays, z_far, frame=frames, z0=z0, u_start=u0, **{"overstep": fine_overstep, **kw})
        hits.ray_evals += cone.ray_evals
    valid = grid.valid.repeat(B)
    if not bool(valid.all()):
        hits.depth = torch.where(valid, hits.depth, torch.full_like(hits.depth, float("inf")))
        hits.hit = hits.hit & valid
    return hits
