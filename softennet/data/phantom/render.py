"""Render phantom sequences and write them in the SimCol3D layout (docs/method.md#simcol3d and docs/method.md#the-embedded-phantom).

Layout of ``out_dir``::

    Frames_<SEQ>/FrameBuffer_NNNN.png   8-bit RGB
    Frames_<SEQ>/Depth_NNNN.png         16-bit grey, code = round(z / 20 cm * 65280), z-depth, capped
    SavedPosition_<SEQ>.txt             "tx ty tz" per frame (cm)
    SavedRotationQuaternion_<SEQ>.txt   "qx qy qz qw" per frame
    cam.txt                             3x3 K, row-major (pinhole part; xi, alpha in the manifest)
    manifest.json                       options, camera, sequences, splits, version (written last)

Poses are camera-to-world in Unity's left-handed frame, as SimCol3D stores them: with the
right-handed render pose ``P_rh`` and ``F = diag(1, -1, 1, 1)``, the files hold ``P_lh = F P_rh F``
(so a reader recovers ``P_rh = F P_lh F``). Line ``i`` belongs to frame ``i``.

Crash safety: each sequence is rendered into a hidden temporary folder and renamed into place,
its pose files are written atomically, and ``manifest.json`` (the mark of a complete data set)
is written last, atomically. Output bytes depend only on the options (fixed PNG compression,
no time stamps).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np
import torch

from softennet.bars import progress_bar
from softennet.data import images
from softennet.data.phantom import colon as _colon, march, raycast, shading, texture
from softennet.data.phantom.options import (PhantomOptions, RENDER_VERSION, camera_vector, options_hash,
                                            sequence_name, splits)
from softennet.data.phantom.trajectory import make_trajectory
from softennet.errors import DataError, UserError
from softennet.paths import phantom_cache_root
from softennet.version import __version__

Z_FAR_CM = 30.0       # rays give up here; beyond the depth cap only the image needs the wall
TEXEL_CM = 0.025
PNG_COMPRESSION = 6   # fixed: same options, same bytes
_OURS = re.compile(r"^(Frames_S\d+|SavedPosition_S\d+\.txt|SavedRotationQuaternion_S\d+\.txt|cam\.txt|manifest\.json)$")
F_FLIP = np.diag([1.0, -1.0, 1.0, 1.0])


class OutputNotEmptyError(UserError):
    """The output folder holds files and ``force`` was not given."""


# ---------------------------------------------------------------------------------------------
# rendering


@contextmanager
def _torch_threads(n: int):
    """Small per-ray kernels: extra intra-op threads only add contention (a shared 2-core box
    slowed down 100x with 2 threads); parallelism belongs across sequences instead."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class SequenceRenderer:
    """One procedural colon, its camera path, texture and rays; renders frame by frame."""

    def __init__(self, options: PhantomOptions, index: int):
        o = options
        self.options = o
        self.index = index
        self.name = sequence_name(index)
        self.material_id, self.lighting_id = o.variant(index)
        self.material = texture.MATERIALS[self.material_id - 1]
        self.lighting = shading.LIGHTINGS[self.lighting_id - 1]
        rng = np.random.default_rng([o.seed, index])
        radius = o.radius_cm * rng.uniform(0.9, 1.1)
        start = 3.0
        length = start + o.frames * o.step_cm * 1.35 + Z_FAR_CM * 1.6 + 5.0
        self.colon = _colon.make_colon(rng, length, _colon.ColonParams(radius=radius))
        self.trajectory = make_trajectory(rng, self.colon, o.frames, o.step_cm, start=start)
        self.texture = texture.MipTexture(texture.make_texture(rng, self.colon.length, radius, self.material,
                                                               texel=TEXEL_CM), TEXEL_CM)
        self.cam = torch.tensor(camera_vector(o), dtype=torch.float32)
        from softennet.geometry.cameras import pixel_grid, unproject

        uv = pixel_grid(o.size, o.size, dtype=torch.float32)
        rays, valid = unproject(uv[None], self.cam[None], o.camera)
        if not bool(valid.all()):
            raise UserError(f"phantom: {int((~valid).sum())} pixels have no forward ray for camera={o.camera} "
                            f"fov_deg={o.fov:g} xi={o.xi} alpha={o.alpha} principal_offset={list(o.principal_offset)}: "
                            "lower fov_deg or the offset (a z-depth needs every ray less than 90 deg off the axis)")
        self.grid = march.TileGrid(rays[0], valid[0], o.size, o.size)
        self.rays = self.grid.rays
        self.ray_len = self.rays.norm(dim=1)
        self.bounds = march.window_bounds(self.colon)
        # angular size of a pixel along each ray (radians): footprint for the texture's level of detail
        self.pixel_angle = self._pixel_angle(uv)
        self.ray_evals = 0

    def _pixel_angle(self, uv: torch.Tensor) -> torch.Tensor:
        from softennet.geometry.cameras import unproject

        o = self.options
        step = uv.clone()
        step[:, 0] += 1.0
        r1, _ = unproject(step[None], self.cam[None], o.camera)
        a = self.rays / self.ray_len[:, None]
        b = r1[0] / r1[0].norm(dim=1, keepdim=True)
        return torch.acos((a * b).sum(1).clamp(-1, 1)).clamp_min(1e-6)

    def render(self, frames: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Frames ``frames`` traced together: a list of (RGB (H, W, 3) uint8, depth codes (H, W) uint16)."""
        o = self.options
        tr = self.trajectory
        win = raycast.stack_windows([raycast.camera_window(self.colon, float(tr.s[k]), tr.R[k], tr.t[k],
                                                           ahead=Z_FAR_CM * 1.5, extra=self.bounds) for k in frames])
        hits = march.trace_image(win, self.grid, Z_FAR_CM)
        self.ray_evals += hits.ray_evals
        B = len(frames)
        n = B * o.size * o.size
        rgb = torch.empty(n, 3, dtype=torch.uint8)
        HW = o.size * o.size
        # per-pixel shading in chunks: small temporaries are much cheaper than full-batch ones
        for k in range(0, n, march.CHUNK):
            sl = slice(k, min(k + march.CHUNK, n))
            pix = torch.arange(sl.start, sl.stop) % HW
            rays, ray_len = self.rays.index_select(0, pix), self.ray_len.index_select(0, pix)
            hit = hits.hit[sl]
            z = torch.where(hit, hits.depth[sl], torch.zeros_like(hits.depth[sl]))
            normal = hits.normal[sl]
            points = rays * z[:, None]
            cos_inc = (-(normal * rays).sum(1) / ray_len).abs().clamp_min(0.2)
            footprint = ray_len * z * self.pixel_angle.index_select(0, pix) / cos_inc
            albedo = self.texture.sample(hits.s[sl], hits.cos_t[sl], hits.sin_t[sl], footprint)
            if o.albedo_only:
                value = shading.albedo_only(albedo)
            else:
                value = shading.shade(points, normal, albedo, self.material, self.lighting)
            value = torch.where(hit[:, None], value, torch.zeros_like(value))
            rgb[sl] = (value * 255).round().clamp(0, 255).to(torch.uint8)
        rgb = rgb.view(B, o.size, o.size, 3).numpy()
        cap = o.depth_cap_cm
        depth = torch.where(hits.hit & (hits.depth < cap), hits.depth, torch.full_like(hits.depth, cap))
        codes = images.encode_depth(depth.numpy()).reshape(B, o.size, o.size)
        return [(rgb[b], codes[b]) for b in range(B)]

    def poses_unity(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions (F, 3) cm, quaternions (F, 4) xyzw) of ``F P_rh F`` (Unity's left-handed frame)."""
        P = F_FLIP @ self.trajectory.poses() @ F_FLIP
        return P[:, :3, 3], matrix_to_quaternion_xyzw(P[:, :3, :3])


def frames_per_batch(size: int, rays: int = 2 ** 19) -> int:
    """Frames traced together: about ``rays`` rays per batch (amortises the per-iteration
    overhead of the few rays still searching at the end of each trace)."""
    return max(1, rays // (size * size))


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) unit quaternions ``(x, y, z, w)`` with ``w >= 0`` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    out = np.empty((R.shape[0], 4))
    for n, m in enumerate(R):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        diag = [m[0, 0], m[1, 1], m[2, 2]]
        if tr >= max(diag):
            w = 0.5 * np.sqrt(max(1 + tr, 0))
            x, y, z = (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)
        else:
            i = int(np.argmax(diag))
            j, k = (i + 1) % 3, (i + 2) % 3
            q = np.empty(3)
            q[i] = 0.5 * np.sqrt(max(1 + m[i, i] - m[j, j] - m[k, k], 0))
            q[j] = (m[j, i] + m[i, j]) / (4 * q[i])
            q[k] = (m[k, i] + m[i, k]) / (4 * q[i])
            w = (m[k, j] - m[j, k]) / (4 * q[i])
            x, y, z = q
        q4 = np.array([x, y, z, w])
        q4 /= np.linalg.norm(q4)
        out[n] = q4 if q4[3] >= 0 else -q4
    return out


# ---------------------------------------------------------------------------------------------
# files


def write_png(path: Path, array: np.ndarray) -> None:
    """8/16-bit PNG through OpenImageIO with a fixed compression level (deterministic bytes)."""
    import OpenImageIO as oiio

    array = np.ascontiguousarray(array if array.ndim == 3 else array[..., None])  # never 2-D to OIIO
    h, w, c = array.shape
    fmt = {np.dtype(np.uint8): oiio.UINT8, np.dtype(np.uint16): oiio.UINT16}[array.dtype]
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("png:compressionLevel", PNG_COMPRESSION)
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise DataError(f"{path}: no OpenImageIO PNG writer ({oiio.geterror()})")
    try:
        if not (out.open(str(path), spec) and out.write_image(array)):
            raise DataError(f"{path}: write failed ({out.geterror()})")
    finally:
        out.close()


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished folder into place, replacing an older one (rename aside, then delete)."""
    old = None
    if final.exists():
        old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _prepare_out(out_dir: Path, force: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = sorted(p.name for p in out_dir.iterdir())
    if entries and not force:
        shown = ", ".join(entries[:5]) + (" ..." if len(entries) > 5 else "")
        raise OutputNotEmptyError(f"{out_dir}: folder is not empty ({shown}); pass --force (force=True) "
                                  "to replace the phantom files in it")
    # forced: first drop the manifest (the folder no longer counts as complete), then our old files
    for name in entries:
        if _OURS.match(name):
            p = out_dir / name
            if name == "manifest.json":
                p.unlink()
    for name in entries:
        p = out_dir / name
        if _OURS.match(name) and p.exists():
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def _fmt_rows(rows: np.ndarray, digits: int) -> str:
    return "".join(" ".join(f"{v:.{digits}f}" for v in row) + "\n" for row in rows)


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
    return progress_bar(TextColumn("[bold]phantom[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeRemainingColumn(), disable=not enabled, transient=False)


def render_sequence(options: PhantomOptions, index: int, out_dir: Path,
                    advance: Optional[Callable[[], None]] = None, timing: Optional[dict] = None) -> dict:
    """Render sequence ``index`` into ``out_dir`` (frames folder + pose files); returns its manifest entry.

    ``timing``, when given, gets ``render_s`` (tracing and shading) and ``write_s`` (PNG files) added.
    """
    import time

    out_dir = Path(out_dir)
    r = SequenceRenderer(options, index)
    batch = frames_per_batch(options.size)
    final = out_dir / f"Frames_{r.name}"
    tmp = out_dir / f".tmp-Frames_{r.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    render_s = write_s = 0.0
    try:
        for start in range(0, options.frames, batch):
            ks = list(range(start, min(start + batch, options.frames)))
            t0 = time.perf_counter()
            rendered = r.render(ks)
            render_s += time.perf_counter() - t0
            for k, (rgb, codes) in zip(ks, rendered):
                t0 = time.perf_counter()
                write_png(tmp / f"FrameBuffer_{k:04d}.png", rgb)
                write_png(tmp / f"Depth_{k:04d}.png", codes)
                write_s += time.perf_counter() - t0
                if advance:
                    advance()
        pos, quat = r.poses_unity()
        _atomic_text(out_dir / f"SavedPosition_{r.name}.txt", _fmt_rows(pos, 6))
        _atomic_text(out_dir / f"SavedRotationQuaternion_{r.name}.txt", _fmt_rows(quat, 9))
        _replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if timing is not None:
        timing["render_s"] = timing.get("render_s", 0.0) + render_s
        timing["write_s"] = timing.get("write_s", 0.0) + write_s
    return {"name": r.name, "material": r.material_id, "lighting": r.lighting_id,
            "material_name": r.material.name, "lighting_name": r.lighting.name, "frames": options.frames,
            "radius_cm": round(float(r.colon.params.radius), 6), "ray_evals_per_pixel":
            round(r.ray_evals / (options.frames * options.size ** 2), 3)}


def _worker_sequence(options: PhantomOptions, index: int, out_dir: str) -> tuple[dict, dict]:
    """Process-pool entry: one sequence, single-threaded (see :func:`_torch_threads`)."""
    timing: dict = {}
    with _torch_threads(1), torch.no_grad():
        entry = render_sequence(options, index, Path(out_dir), timing=timing)
    return entry, timing


def default_workers(options: PhantomOptions) -> int:
    """Processes for :func:`render_dataset`: one per core (at most 2) for jobs of more than ~2 s,
    else 1 (starting a worker costs about a second). Output bytes do not depend on it."""
    big = options.sequences >= 2 and options.frames * options.size ** 2 >= 2 ** 21
    return max(1, min(2, os.cpu_count() or 1, options.sequences)) if big else 1


def manifest_for(options: PhantomOptions, entries: list[dict]) -> dict:
    cam = camera_vector(options)
    names = [e["name"] for e in entries]
    man = {
        "format": "softennet-phantom",
        "layout": "simcol3d",
        "version": __version__,
        "render_version": RENDER_VERSION,
        "seed": options.seed,
        "options": options.to_dict(),
        "options_hash": options_hash(options),
        "camera": options.camera,
        "size": options.size,
        "fov_deg": options.fov,
        "cam": cam,
        "depth_max_cm": images.DEPTH_RANGE_CM,
        "depth_code_max": images.SIMCOL_DEPTH_CODES,
        "depth_cap_cm": options.depth_cap_cm,
        "depth": "z-depth along the optical axis",
        "pose_convention": "camera-to-world, Unity left-handed (P_lh = F P_rh F, F = diag(1,-1,1,1)); "
                           "camera x right, y down, z forward; cm",
        "albedo_only": options.albedo_only,
        "sequences": entries,
        "splits": splits(names),
        "splits_rule": "last sequence = test, the one before = val, rest = train (>= 3 sequences); "
                       "fewer: all sequences in every split",
    }
    if options.camera == "double_sphere":
        man["xi"], man["alpha"] = cam[4], cam[5]
    return man


def render_dataset(out_dir: Union[str, Path], options: PhantomOptions, force: bool = False,
                   progress: bool = True, workers: Optional[int] = None, timing: Optional[dict] = None) -> dict:
    """Render the whole data set into ``out_dir`` (refused if it is not empty, unless ``force``).

    ``workers`` processes render sequences in parallel (``None``: :func:`default_workers`); the files
    are the same for any number. ``timing``, when given, gets ``render_s`` / ``write_s`` summed over
    sequences (seconds of tracing + shading and of PNG writing) and ``workers``.
    Returns the manifest (also written to ``out_dir/manifest.json``, last).
    """
    out_dir = Path(out_dir)
    if workers is None:
        workers = default_workers(options)
    if not isinstance(workers, int) or workers < 1:
        raise UserError(f"phantom: workers={workers!r}: expected a positive integer")
    _prepare_out(out_dir, force)
    K = camera_vector(options)
    _atomic_text(out_dir / "cam.txt", _fmt_rows(np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]]), 6))
    timing = {} if timing is None else timing
    timing["workers"] = workers
    entries: list[Optional[dict]] = [None] * options.sequences
    with _progress(progress) as bar:
        task = bar.add_task(f"{options.sequences} x {options.frames} frames, {options.size} px",
                            total=options.sequences * options.frames)
        if workers == 1:
            with _torch_threads(1), torch.no_grad():
                for i in range(options.sequences):
                    entries[i] = render_sequence(options, i, out_dir, advance=lambda: bar.advance(task),
                                                 timing=timing)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(_worker_sequence, options, i, str(out_dir)): i
                           for i in range(options.sequences)}
                for fut in as_completed(futures):
                    entry, t = fut.result()
                    entries[futures[fut]] = entry
                    for key in ("render_s", "write_s"):
                        timing[key] = timing.get(key, 0.0) + t.get(key, 0.0)
                    bar.advance(task, options.frames)
    man = manifest_for(options, entries)
    _atomic_text(out_dir / "manifest.json", json.dumps(man, indent=2, sort_keys=True) + "\n")
    return man


# ---------------------------------------------------------------------------------------------
# cache


def default_cache_root() -> Path:
    """``$SOFTENNET_CACHE`` or ``~/.cache/softennet/phantom`` (the rule lives in :mod:`softennet.paths`)."""
    return phantom_cache_root()


def ensure_phantom(options: PhantomOptions, cache_root: Union[str, Path, None] = None,
                   progress: bool = True) -> Path:
    """The rendered data set for ``options``: ``cache_root/<hash of options>/``, rendered on first use.

    Safe when several processes race: each renders into its own temporary folder and renames it
    into place; whoever comes second finds the finished folder and drops its own copy.
    """
    root = Path(cache_root).expanduser() if cache_root is not None else default_cache_root()
    final = root / options_hash(options)
    if (final / "manifest.json").is_file():
        return final
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        render_dataset(tmp, options, force=False, progress=progress)
        try:
            os.rename(tmp, final)
        except OSError:
            if (final / "manifest.json").is_file():  # another process finished first
                shutil.rmtree(tmp, ignore_errors=True)
            else:  # a folder without a manifest is an incomplete leftover: replace it
                _replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
