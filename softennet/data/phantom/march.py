"""Plane march: ray casting of the colon through its centreline's normal planes, coarse to fine.

Every table sample ``i`` of a camera-frame :class:`~.raycast.Window` defines a plane through
``c_i`` with normal ``T_i``. A ray ``p = z d`` (``d_z = 1``) crosses it at ``z_i = (c_i . T_i) / a_i``,
``a_i = d . T_i``, at the in-plane point ``(x, y) = z_i (d . N_i, d . B_i) - (c_i . N_i, c_i . B_i)``, where
the wall function ``f = r(s_i, theta) - rho`` is exact (no centreline projection to solve). The
march variable is the arc length ``s``: as ``s`` grows the crossing slides along the ray
(``dz/ds = [(1 + k1 c.N + k2 c.B) a - c.T (k1 d.N + k2 d.B)] / a^2`` and ``d(x, y)/ds = dz/ds (d.N, d.B)``
with the table's parallel-transport frame), which gives ``df/ds`` in closed form.

A step from plane ``i`` is certified when a lower bound of ``f`` ahead stays positive:
``f(s_i + h) >= f_i + f'_i h - M2 h^2 / 2`` with ``M2`` a bound on ``|f''|`` along the ray built from
:meth:`~.colon.Colon.bounds` (over +-2 cm and over +-0.3 cm, whichever allows more) and the
crossing's lateral speed ``v`` (``|rho''| <= v^2 / rho``, ``|theta'| <= v / rho``); down the middle of
the tube a second bound (the smallest radius within 6 cm against ``rho + v h + kappa h^2 / 2``)
allows long steps. The largest certified ``h`` approaches the Newton step near a smooth wall and
shrinks near folds, so rays converge quickly without stepping over thin fold tips; the march moves
in whole planes (``floor(OMEGA h / ds)``; ``OMEGA`` = 1.5 for pixel rays, 1 for cones, the bound
being conservative by more than that in dense-reference checks), ``ds`` being the table spacing.

Coarse to fine: one cone per tile of a tile hierarchy (16 and 4 pixels) marches against the wall
shrunk by the cone's footprint on the plane; each child starts at its parent's last certified
plane (the last few percent of slow cones hand over early, so only the pixel level has a long
tail of steps). A pixel ray stops at the first plane outside the wall; the hit is the root of the
cubic Hermite of ``f`` (values and slopes) between that plane and the previous one, its depth the
Hermite of ``z`` there. A ray may land up to ``OVERSHOOT`` planes past its certified step when
its Newton root is there, which makes the uncertified part of a bracket no thicker than two
planes (the table's resolution). Surface attributes (angle, radius, normal) come from the
nearest-sample model of :mod:`.raycast` at the hit.

Rays that meet a plane almost edge-on (``a_i < A_MIN |d|``, beyond ~84 degrees from the tangent;
only in the corners of wide double-sphere views) are handed to :func:`.raycast.trace`.

Work is in 1-D float32 tensors over all rays of all frames in the batch, evaluated in chunks of
``CHUNK`` rays (small temporaries are much cheaper than batch-sized ones); finished rays leave the
working set after every step.
"""
from __future__ import annotations

import torch

from softennet.data.phantom import raycast as _rc
from softennet.data.phantom.raycast import Hits, Window

# extra rows of the window table (after raycast's 24): bounds from Colon.bounds()
_RSS, _RST, _RTT = 24, 25, 26          # over +-H_MAX
_LSS, _LST, _LTT = 27, 28, 29          # over +-H_LOCAL
_RMIN = 30                             # smallest wall radius over +-H_AXIS
_DCT = 31                              # 1 + k1 c.N + k2 c.B: d(c.T)/ds (added per batch: prepare())
ROWS = 32
A_MIN = 0.1        # planes met at a smaller cosine go to the z-march fallback
H_MAX = 1.5        # cm: longest step (the wide bounds hold over +-2 cm windows)
H_LOCAL = 0.25     # cm: longest step under the local bounds (which hold over +-0.3 cm)
H_AXIS = 6.0       # cm: longest step of the lumen bound (smallest radius over +-6 cm)
VMAX_AXIS = 0.7    # the lumen bound only for rays this slow across the planes (v = tan of their angle)
KAPPA = 0.12       # 1/cm: bound on the centreline curvature (ColonParams.max_curvature, with slack)
RHO_FLOOR = 0.5    # cm: floor of the distance from the centreline inside the curvature bound
M2_SLACK = (1.3, 0.05)  # M2 <- 1.3 * M2 + 0.05: unmodelled frame rotation along the step
OMEGA = 1.5        # pixel rays step OMEGA times the certified distance (cones: OMEGA_CONE)
OMEGA_CONE = 1.0
OVERSHOOT = 2      # planes a ray may step past its certified step to land just beyond its Newton root


class _Plane:
    """Wall function at plane columns ``i`` for rays ``(dx, dy, 1)`` (1-D tensors, length n).

    ``amin_d`` (n,) is ``A_MIN |d|``: planes with ``d . T`` below it are edge-on (``edge``).
    """

    __slots__ = ("f", "fp", "z", "zp", "m2", "m2_local", "cap", "edge", "h_axis")

    def __init__(self, win: Window, dx, dy, i, amin_d, cone=None):
        R = _rc
        G = win.rows.index_select(1, i)
        a = torch.addcmul(torch.addcmul(G[R._TZ], dx, G[R._TX]), dy, G[R._TY])
        n_ = torch.addcmul(torch.addcmul(G[R._NZ], dx, G[R._NX]), dy, G[R._NY])
        b_ = torch.addcmul(torch.addcmul(G[R._BZ], dx, G[R._BX]), dy, G[R._BY])
        cT = G[R._CT]
        self.edge = a < amin_d
        a_c = a.clamp_min_(1e-3)
        inv_a = a_c.reciprocal()
        z = cT * inv_a
        x = (z * n_).sub_(G[R._CN])  # crossing point in the plane: z d.N - c.N, z d.B - c.B
        y = (z * b_).sub_(G[R._CB])
        r2 = torch.addcmul(x * x, y, y).clamp_min_(1e-12)
        inv_rho = r2.rsqrt()
        rho = r2.mul_(inv_rho)
        c, s = x.mul_(inv_rho), y.mul_(inv_rho)
        c2 = c * c
        c3 = (c2 * 4).sub_(3).mul_(c)
        s3 = c2.mul_(4).sub_(1).mul_(s)
        g0, g1, g2, g3, g4 = (G[R._G0 + k] for k in range(5))
        f = torch.addcmul(torch.addcmul(torch.addcmul(torch.addcmul(g0, g1, c3), g2, s3), g3, c), g4, s).sub_(rho)
        # dz/ds along the plane sweep, and f' = r_s + r_theta theta' - rho' with (x, y)' = z' (d.N, d.B)
        da = torch.addcmul(G[R._K1] * n_, G[R._K2], b_)
        zp = (G[_DCT] * a_c).addcmul_(cT, da, value=-1).mul_(inv_a).mul_(inv_a)
        cn = torch.addcmul(c * n_, s, b_)          # rho' / z'
        sn = torch.addcmul(c * b_, s, n_, value=-1)  # rho theta' / z'
        r_s = torch.addcmul(torch.addcmul(torch.addcmul(torch.addcmul(G[R._D0], G[R._D0 + 1], c3),
                                                        G[R._D0 + 2], s3), G[R._D0 + 3], c), G[R._D0 + 4], s)
        r_t = (g2 * c3).addcmul_(g1, s3, value=-1).mul_(3).addcmul_(g4, c).addcmul_(g3, s, value=-1)
        fp = r_s.add_(r_t.mul_(inv_rho).mul_(sn).sub_(cn).mul_(zp))
        v = torch.addcmul(n_ * n_, b_, b_).sqrt_().mul_(zp.abs())  # lateral speed of the crossing
        rho_w = rho
        rho_out = rho  # farthest ray of the cone from the centreline
        v_out = v
        if cone is not None:
            # every ray of the cone crosses the plane within Rc of the axis' crossing: shrink the
            # wall by Rc times the in-plane gradient bound (Rc grows like z: dRc/ds = Rc z' / z)
            Rc = cone * z * inv_a
            rho_w = (rho - Rc).clamp_min_(RHO_FLOOR)
            grad = 1 + (3 * torch.sqrt(g1 * g1 + g2 * g2) + torch.sqrt(g3 * g3 + g4 * g4)) / rho_w
            f = f - grad * Rc
            dR = Rc * zp / z.clamp_min(1e-3)
            fp = fp - grad * dR
            rho_out = rho + Rc
            v_out = v + dR.abs()
        rho_b = rho_w.clamp_min(RHO_FLOOR)
        vr = v / (0.7 * rho_b)
        common = v * vr * M2_SLACK[0]
        # the bound rows carry the slack already: M2 = S (R_ss + 2 R_st vr + R_tt vr^2 + v vr) + c
        self.m2 = torch.addcmul(G[_RSS], vr, torch.addcmul(G[_RST], vr, G[_RTT])).add_(common)
        self.m2_local = torch.addcmul(G[_LSS], vr, torch.addcmul(G[_LST], vr, G[_LTT])).add_(common)
        # keep rho above 0.7 rho along the step, so the bound above holds
        self.cap = (0.3 * rho_b / v.clamp_min(1e-6)).clamp_max_(H_MAX)
        # lumen bound: r >= r_min ahead and rho(s + h) <= rho + v h + KAPPA (1 + v^2) h^2 / 2, so the
        # ray stays inside while that stays below r_min (long steps down the middle of the tube)
        gap = (G[_RMIN] - 1.02 * rho_out - 0.01).clamp_min_(0).mul_(v_out < VMAX_AXIS)
        kap = (v_out * v_out).add_(1).mul_(KAPPA)
        root = torch.addcmul(v_out * v_out, kap, gap, value=2.0).sqrt_().add_(v_out)
        self.h_axis = (2 * gap).div_(root).clamp_max_(H_AXIS)
        self.f, self.fp, self.z, self.zp = f, fp, z, zp


def _safe_step(f, fp, m2, cap):
    """Largest h with f + fp h - m2 h^2 / 2 > 0 (f > 0), capped; 0 where f <= 0."""
    fpos = f.clamp_min(0)
    disc = torch.sqrt(torch.addcmul(fp * fp, m2, fpos, value=2.0))
    h = 2 * fpos / (disc - fp).clamp_min(1e-12)
    return torch.minimum(h, cap)


def _hermite_root(f0, m0, f1, m1):
    """Root t in [0, 1] of the cubic Hermite with values f0 > 0 >= f1 and slopes m0, m1 (per unit t):
    the secant root, then one Newton step on the cubic."""
    t = (f0 / (f0 - f1).clamp_min(1e-12)).clamp(0, 1)
    t2, t3 = t * t, t * t * t
    H = (2 * t3 - 3 * t2 + 1) * f0 + (t3 - 2 * t2 + t) * m0 + (3 * t2 - 2 * t3) * f1 + (t3 - t2) * m1
    dH = (6 * t2 - 6 * t) * (f0 - f1) + (3 * t2 - 4 * t + 1) * m0 + (3 * t2 - 2 * t) * m1
    step = H / torch.where(dH < -1e-12, dH, torch.full_like(dH, -1e-12))
    return (t - step).clamp(0, 1)


# rows of march()'s state: direction, next column to evaluate, last column, ray index, A_MIN |d|;
# then two banks (the current and the previous plane, swapping roles every step) of column, f, f', z, z'
_DX, _DY, _I, _HI, _IDX, _AMIN = range(6)
_BANK = (6, 11)
_IC, _F, _DF, _Z, _V = range(5)   # offsets inside a bank
_NROWS = 16                       # (+ the cone footprint factor for cones)
CONE_TAIL = 0.03  # cones stop once this share of them is still marching
CHUNK = 65536  # rays per evaluation: temporaries stay small (allocator-friendly, cache-resident)


def _step(win: Window, S: torch.Tensor, flags: torch.Tensor, cur: int, z_far: float, ds: float,
          is_cone: bool) -> None:
    """One march step for a state chunk ``S`` (rows above) into bank ``cur``; ``flags`` (3, n) bool
    receives done / outside / edge-on. In place."""
    c0 = _BANK[cur]
    S[c0 + _IC] = S[_I]
    P = _Plane(win, S[_DX], S[_DY], S[_I].long(), S[_AMIN], S[_NROWS] if is_cone else None)
    f = P.f
    h = torch.maximum(torch.maximum(_safe_step(f, P.fp, P.m2, P.cap),
                                    _safe_step(f, P.fp, P.m2_local, P.cap.clamp_max(H_LOCAL))), P.h_axis)
    steps = torch.floor(h * ((OMEGA_CONE if is_cone else OMEGA) / ds))
    if not is_cone and OVERSHOOT:
        # land on the plane just past the Newton root when it is at most OVERSHOOT planes beyond the
        # certified step: the bracket's uncertified part is then as thin as a forced one-plane step
        newton = torch.ceil(f / (-P.fp).clamp_min(1e-6) * (1.0 / ds))
        steps = torch.maximum(steps, torch.minimum(newton, steps + OVERSHOOT))
    outside = f <= 0
    # cones end where they cannot advance a whole plane; rays where they are outside
    done = outside | (P.z >= z_far) | P.edge | (S[_I] >= S[_HI])
    if is_cone:
        done |= steps < 1
    S[c0 + _F], S[c0 + _DF], S[c0 + _Z], S[c0 + _V] = f, P.fp, P.z, P.zp
    flags[0], flags[1], flags[2] = done, outside, P.edge
    torch.minimum(S[_I] + steps.clamp_min_(1), S[_HI], out=S[_I])


def _initial_state(win: Window, dirs: torch.Tensor, frame: torch.Tensor, start: torch.Tensor,
                   cone: torch.Tensor | None) -> torch.Tensor:
    """March state (rows above, ``(_NROWS [+ 1], N)``) of rays ``dirs`` (N, 3) at column ``start`` (N,)."""
    n = dirs.shape[0]
    hi = (win.base + win.count - 1).index_select(0, frame)
    # float32 holds the integer columns exactly below 2^24; f < 0 in the previous bank: no
    # previous plane yet
    S = torch.zeros(_NROWS + (cone is not None), n, dtype=win.rows.dtype)
    S[_DX], S[_DY], S[_I], S[_HI], S[_IDX] = dirs[:, 0], dirs[:, 1], torch.minimum(start, hi), hi, torch.arange(n)
    S[_AMIN] = A_MIN * torch.sqrt(1 + S[_DX] * S[_DX] + S[_DY] * S[_DY])
    S[_BANK[0] + _F] = S[_BANK[1] + _F] = -1.0
    if cone is not None:
        S[_NROWS] = cone
    return S


def _bracket_hit(D: torch.Tensor, have: torch.Tensor, cur: int, ds: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(z, u) (n,) of the wall crossing of finished rays ``D`` (state columns): the root of the cubic
    Hermite of ``f`` between the previous bank and bank ``cur``, and the Hermite of ``z`` there. Rays
    without a previous plane inside (``~have``) take bank ``cur``'s plane."""
    c0, p0 = _BANK[cur], _BANK[1 - cur]
    hcm = (D[c0 + _IC] - D[p0 + _IC]) * ds
    t = _hermite_root(D[p0 + _F], D[p0 + _DF] * hcm, D[c0 + _F], D[c0 + _DF] * hcm)
    t = torch.where(have, t, torch.ones_like(t))
    t2, t3 = t * t, t * t * t
    z1 = D[c0 + _Z]
    z0 = torch.where(have, D[p0 + _Z], z1)
    z_hit = ((2 * t3 - 3 * t2 + 1) * z0 + (t3 - 2 * t2 + t) * D[p0 + _V] * hcm
             + (3 * t2 - 2 * t3) * z1 + (t3 - t2) * D[c0 + _V] * hcm)
    return z_hit, D[p0 + _IC] + t * (D[c0 + _IC] - D[p0 + _IC])


class _MarchResult:
    """What :func:`march` returns, filled in as rays finish (all (N,), indexed by ray).

    z: hit z-depth (``inf``: miss); u: hit column (float); safe: a cone's last safe column (int64);
    edge: met an edge-on plane (rays: also those still marching at the iteration cap, for the z-march).
    """

    def __init__(self, start: torch.Tensor, dtype: torch.dtype, is_cone: bool, z_far: float, ds: float):
        n = start.shape[0]
        self.is_cone, self.z_far, self.ds = is_cone, z_far, ds
        self.z = torch.full((n,), float("inf"), dtype=dtype)
        self.u = torch.zeros(n, dtype=dtype)
        self.safe = start.clone()
        self.edge = torch.zeros(n, dtype=torch.bool)

    def finish(self, D: torch.Tensor, outside: torch.Tensor, edge: torch.Tensor, cur: int) -> None:
        """Record finished rays ``D`` (state columns) whose last step went into bank ``cur``."""
        ids = D[_IDX].long()
        self.edge[ids] = edge
        c0, p0 = _BANK[cur], _BANK[1 - cur]
        have = outside & (D[p0 + _F] > 0)
        if self.is_cone:
            self.safe[ids] = torch.where(have, D[p0 + _IC], D[c0 + _IC]).long()
            return
        z_hit, u_hit = _bracket_hit(D, have, cur, self.ds)
        self.z[ids] = torch.where(outside & (z_hit < self.z_far), z_hit, torch.full_like(z_hit, float("inf")))
        self.u[ids] = u_hit

    def give_up(self, S: torch.Tensor) -> None:
        """Rays still marching at the iteration cap: cones stay where they are, rays go to the fallback."""
        ids = S[_IDX].long()
        if self.is_cone:
            self.safe[ids] = S[_I].long()
        else:
            self.edge[ids] = True


def march(win: Window, dirs: torch.Tensor, frame: torch.Tensor, start: torch.Tensor, z_far: float,
          cone: torch.Tensor | None = None, max_iter: int = 400, min_active: int = 0):
    """March rays plane by plane from column ``start`` (a plane known to be in front of any wall).

    Args:
        win: stacked camera-frame window whose rows carry the bound rows (:func:`window_bounds`).
        dirs: (N, 3) ray directions, ``d_z = 1``; frame: (N,) frame index of each ray.
        start: (N,) int64 window column to start at.
        cone: optional (N,) cone footprint factor (:class:`TileGrid`): march the cone instead.
        max_iter, min_active: stop after ``max_iter`` steps or once at most ``min_active`` rays are still
            marching (cones: their current plane is safe, the finer level takes over; rays: the
            z-march takes over).
    Returns:
        cone: ``(safe, edge, evals)``: safe (N,) int64 last column every ray of the cone is known to
        reach inside the tube; edge (N,) bool: met an edge-on plane.
        rays: ``(z, u, edge, evals)``: z (N,) hit z-depth (``inf``: miss), u (N,) hit column (float),
        edge (N,) bool: rays to trace with the z-march instead.
    """
    is_cone = cone is not None
    S = _initial_state(win, dirs, frame, start, cone)
    out = _MarchResult(start, win.rows.dtype, is_cone, z_far, win.ds)
    flag_buf = torch.zeros(3, dirs.shape[0], dtype=torch.bool)
    evals = 0
    cur = 0
    for _ in range(max_iter):
        m = S.shape[1]
        if m <= min_active:
            break
        evals += m
        flags = flag_buf[:, :m]
        for k in range(0, m, CHUNK):
            _step(win, S[:, k:k + CHUNK], flags[:, k:k + CHUNK], cur, z_far, win.ds, is_cone)
        done = flags[0]
        n_done = int(done.sum())
        if n_done == m:
            out.finish(S, flags[1], flags[2], cur)
            S = None
            break
        if n_done:
            sel = done.nonzero().squeeze(1)
            out.finish(S.index_select(1, sel), flags[1].index_select(0, sel), flags[2].index_select(0, sel), cur)
            S = S.index_select(1, (~done).nonzero().squeeze(1))
        cur = 1 - cur
    if S is not None:
        out.give_up(S)
    if is_cone:
        return out.safe, out.edge, evals
    return out.z, out.u, out.edge, evals


def prepare(win: Window) -> Window:
    """``win`` (built with ``extra=window_bounds(colon)``) with the march's derived rows: the bound rows
    scaled by the slack and ``1 + k1 c.N + k2 c.B`` appended."""
    rows = win.rows
    if rows.shape[0] == ROWS:
        return win
    if rows.shape[0] != _DCT:
        raise ValueError(f"window has {rows.shape[0]} rows; build it with extra=window_bounds(colon) "
                         f"({_DCT} rows)")
    slack, const = M2_SLACK
    b = rows[_RSS:_RMIN]
    scaled = torch.stack([b[0] * slack + const, b[1] * 2 * slack, b[2] * slack,
                          b[3] * slack + const, b[4] * 2 * slack, b[5] * slack])
    cN, cB = rows[_rc._CN], rows[_rc._CB]
    dct = 1 + rows[_rc._K1] * cN + rows[_rc._K2] * cB
    out = torch.cat([rows[:_RSS], scaled, rows[_RMIN:_RMIN + 1], dct[None]]).contiguous()
    return Window(rows=out, ds=win.ds, s0=win.s0, u_cam=win.u_cam, base=win.base, count=win.count)


def window_bounds(colon):
    """(M, 6) per-sample bound columns of ``colon`` in the order :func:`march` reads them (rows 24..29 of
    a window built by ``raycast.camera_window(..., extra=window_bounds(colon))``)."""
    import numpy as np

    return np.concatenate([colon.bounds(2.0), colon.bounds(H_LOCAL + 0.05),
                           colon.min_radius_within(H_AXIS + 0.1)[:, None]], axis=1)


class TileGrid:
    """Per-pixel rays of an (H, W) camera with a hierarchy of tile cones, computed once.

    rays: (H*W, 3) with ``z == 1`` (row-major); valid: (H*W,) bool. ``levels`` are tile sizes from
    coarse to fine, each dividing the previous and H, W; level ``k`` has ``(H/k)*(W/k)`` cones with
    axes (n, 3), ``z == 1``, and footprint factors ``tan(half angle) |axis|^2 * 1.2``.
    """

    def __init__(self, rays: torch.Tensor, valid: torch.Tensor, H: int, W: int, levels=None):
        if rays.shape != (H * W, 3):
            raise ValueError(f"rays must have shape ({H * W}, 3) for a {H}x{W} image, got {tuple(rays.shape)}")
        self.rays, self.valid, self.H, self.W = rays.contiguous(), valid, H, W
        self.levels = [k for k in (levels or default_levels(H, W)) if k > 1 and H % k == 0 and W % k == 0]
        unit = rays / rays.norm(dim=1, keepdim=True)
        self.axes, self.factor = [], []
        for k in self.levels:
            h, w = H // k, W // k
            tiles = unit.view(h, k, w, k, 3).permute(0, 2, 1, 3, 4).reshape(h * w, k * k, 3)
            axis = tiles.mean(1)
            axis = axis / axis.norm(dim=1, keepdim=True)
            cos_max = (tiles * axis[:, None, :]).sum(-1).min(1).values.clamp(-1, 1)
            tan_half = torch.sqrt(1 - cos_max ** 2) / cos_max.clamp_min(1e-3)
            ax = axis / axis[:, 2:3].clamp_min(1e-6)
            # footprint on a plane crossed at cosine a/|d|: z |d| tan / (a / |d|), stretched for the
            # spread of directions inside the cone
            self.axes.append(ax.contiguous())
            self.factor.append(tan_half * ax.pow(2).sum(1) * (1.2 + 2 * tan_half))

    def children(self, level: int, t: torch.Tensor, B: int) -> torch.Tensor:
        """(B * tiles of level,) -> (B * tiles of level + 1 (or pixels),): each child takes its parent's value."""
        k = self.levels[level]
        kc = self.levels[level + 1] if level + 1 < len(self.levels) else 1
        r = k // kc
        h, w = self.H // k, self.W // k
        return t.view(B, h, 1, w, 1).expand(B, h, r, w, r).reshape(-1)


def default_levels(H: int, W: int) -> list[int]:
    """Tile sizes of the cone hierarchy: 16 and 4 pixels (4 alone below 64 pixels). Finer levels cost
    more in their own steps than they save the pixels (measured at 64 and 256 pixels)."""
    return [16, 4] if min(H, W) >= 64 else [4]


def surface_attributes(win: Window, rays: torch.Tensor, frame: torch.Tensor, z: torch.Tensor, u: torch.Tensor,
                       evals: int = 0) -> Hits:
    """:class:`~.raycast.Hits` at depths ``z`` (N,) (``inf``: miss) with centreline guesses ``u`` (N,) (window
    columns), on the nearest-sample model of :mod:`.raycast` (its angle, radius and inward normal)."""
    dt = win.rows.dtype
    hit = torch.isfinite(z)
    zz = torch.where(hit, z, torch.zeros_like(z))
    lo = win.base.index_select(0, frame)
    hi = lo + win.count.index_select(0, frame) - 1
    i = torch.minimum(torch.maximum(u.round().long(), lo), hi)
    G = win.rows.index_select(1, i)
    dx, dy = rays[:, 0].to(dt).contiguous(), rays[:, 1].to(dt).contiguous()
    R = _rc
    dT = torch.addcmul(torch.addcmul(G[R._TZ], dx, G[R._TX]), dy, G[R._TY])
    dN = torch.addcmul(torch.addcmul(G[R._NZ], dx, G[R._NX]), dy, G[R._NY])
    dB = torch.addcmul(torch.addcmul(G[R._BZ], dx, G[R._BX]), dy, G[R._BY])
    delta = zz * dT - G[R._CT]
    x = zz * dN - G[R._CN]
    y = zz * dB - G[R._CB]
    rho = torch.sqrt(torch.addcmul(x * x, y, y)).clamp_min_(1e-6)
    inv_rho = 1.0 / rho
    c, s = x * inv_rho, y * inv_rho
    c2 = c * c
    c3 = c * (4 * c2 - 3)
    s3 = s * (4 * c2 - 1)
    g = [torch.addcmul(G[R._G0 + k], G[R._D0 + k], delta) for k in range(5)]
    r_s = torch.addcmul(torch.addcmul(torch.addcmul(torch.addcmul(G[R._D0], G[R._D0 + 1], c3), G[R._D0 + 2], s3),
                                      G[R._D0 + 3], c), G[R._D0 + 4], s)
    r_t = 3 * (g[2] * c3 - g[1] * s3) + g[4] * c - g[3] * s
    jac = (1 - G[R._K1] * x - G[R._K2] * y).clamp_min_(0.2)
    u_proj = i.to(dt) + delta / (jac * win.ds)
    # grad(r - rho) = T r_s / jac + e_theta r_t / rho - e_rho points into the lumen: the shading normal
    a_t = r_s / jac
    a_th = r_t * inv_rho
    comps = []
    for k in range(3):
        Tk, Nk, Bk = G[R._TX + k], G[R._NX + k], G[R._BX + k]
        e_rho = c * Nk + s * Bk
        e_th = c * Bk - s * Nk
        comps.append(a_t * Tk + a_th * e_th - e_rho)
    nx, ny, nz = comps
    inv_n = torch.rsqrt(torch.addcmul(torch.addcmul(nx * nx, ny, ny), nz, nz).clamp_min_(1e-24))
    normal = torch.stack([nx * inv_n, ny * inv_n, nz * inv_n], 1)
    s_abs = win.s0.index_select(0, frame) + (u_proj.double() - lo.double()) * win.ds
    return Hits(depth=z, s=s_abs.to(dt), cos_t=c, sin_t=s, rho=rho, normal=normal, hit=hit, u=u_proj, ray_evals=evals)


def _chunked_attributes(win, rays, frame, z, u, evals) -> Hits:
    n = z.numel()
    parts = [surface_attributes(win, rays[k:k + CHUNK], frame[k:k + CHUNK], z[k:k + CHUNK], u[k:k + CHUNK])
             for k in range(0, n, CHUNK)]
    if len(parts) == 1:
        parts[0].ray_evals = evals
        return parts[0]
    cat = {name: torch.cat([getattr(h, name) for h in parts]) for name in
           ("depth", "s", "cos_t", "sin_t", "rho", "normal", "hit", "u")}
    return Hits(ray_evals=evals, **cat)


def trace_image(win: Window, grid: TileGrid, z_far: float) -> Hits:
    """Trace every pixel of every frame in ``win`` (B frames, same camera), coarse to fine.

    ``win`` must carry the bound rows (:func:`window_bounds`). Results are frame-major ``(B * H * W,)``;
    invalid pixels are misses.
    """
    win = prepare(win)
    B, HW = win.batch, grid.H * grid.W
    start = torch.ceil(win.u_cam.double()).long().clamp_max(win.base + win.count - 1)  # first plane ahead
    evals = 0
    cur = None
    for lv, k in enumerate(grid.levels):
        nt = grid.axes[lv].shape[0]
        frames = torch.arange(B).repeat_interleave(nt)
        st = start.index_select(0, frames) if cur is None else cur
        # the last few cones (down the lumen, along grazing walls) hand over to their children early:
        # one long tail of small steps at the finest level instead of one per level
        safe, _, ev = march(win, grid.axes[lv].repeat(B, 1), frames, st, z_far, cone=grid.factor[lv].repeat(B),
                            min_active=int(CONE_TAIL * nt * B))
        evals += ev
        cur = grid.children(lv, safe, B)
    frames = torch.arange(B).repeat_interleave(HW)
    rays = grid.rays.repeat(B, 1)
    st = start.index_select(0, frames) if cur is None else cur
    z, u, edge, ev = march(win, rays, frames, st, z_far)
    evals += ev
    hits = _chunked_attributes(win, rays, frames, z, u, evals + z.numel())
    if bool(edge.any()):
        sel = edge.nonzero().squeeze(1)
        fb = _rc.trace(win, rays.index_select(0, sel), z_far, frame=frames.index_select(0, sel))
        for name in ("depth", "s", "cos_t", "sin_t", "rho", "normal", "hit", "u"):
            getattr(hits, name)[sel] = getattr(fb, name)
        hits.ray_evals += fb.ray_evals
    valid = grid.valid.repeat(B)
    if not bool(valid.all()):
        hits.depth = torch.where(valid, hits.depth, torch.full_like(hits.depth, float("inf")))
        hits.hit = hits.hit & valid
    return hits
