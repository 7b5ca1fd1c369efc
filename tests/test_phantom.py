"""The embedded phantom: layout, determinism, refusal, and geometry checked by an independent reader.

The reader below is deliberately written from scratch (plain OpenImageIO + numpy, its own
quaternion and camera formulas of docs/method.md#simcol3d and docs/method.md#double-sphere), not
``softennet.data.readers``, so a shared misunderstanding of the conventions cannot make writer and
reader agree by accident.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from softennet.cli import main
from softennet.errors import UserError
from softennet.data.phantom import PhantomOptions, PhantomOptionsError, options_hash
from softennet.data.phantom import colon as colon_mod
from softennet.data.phantom import march, raycast
from softennet.data.phantom.options import camera_vector, splits
from softennet.data.phantom.options import options_from_config
from softennet.data.phantom.render import (OutputNotEmptyError, ensure_phantom, matrix_to_quaternion_xyzw,
                                           render_dataset)

F = np.diag([1.0, -1.0, 1.0, 1.0])


# ---------------------------------------------------------------------------------------------
# independent minimal SimCol3D reader


def read_png(path: Path) -> np.ndarray:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    px = np.asarray(inp.read_image(spec.format))
    inp.close()
    return px.reshape(spec.height, spec.width, spec.nchannels)


def quat_to_R(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_sequence(root: Path, name: str):
    """frames (N, H, W, 3) float, depth (N, H, W) cm, right-handed camera-to-world poses (N, 4, 4), K."""
    folder = root / f"Frames_{name}"
    n = len(list(folder.glob("FrameBuffer_*.png")))
    frames = np.stack([read_png(folder / f"FrameBuffer_{i:04d}.png") for i in range(n)]).astype(np.float64) / 255
    depth = np.stack([read_png(folder / f"Depth_{i:04d}.png")[..., 0] for i in range(n)]).astype(np.float64)
    depth = depth / 65280 * 20
    pos = np.loadtxt(root / f"SavedPosition_{name}.txt", ndmin=2)
    quat = np.loadtxt(root / f"SavedRotationQuaternion_{name}.txt", ndmin=2)
    poses = []
    for t, q in zip(pos, quat):
        P = np.eye(4)
        P[:3, :3] = quat_to_R(q)
        P[:3, 3] = t
        poses.append(F @ P @ F)  # Unity left-handed -> right-handed
    K = np.loadtxt(root / "cam.txt")
    return frames, depth, np.stack(poses), K


def unproject_np(H, W, cam, model):
    """(H*W, 3) rays with z = 1 for every pixel (docs/method.md#double-sphere formulas, numpy)."""
    fx, fy, cx, cy, xi, alpha = cam
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    mx, my = ((u - cx) / fx).ravel(), ((v - cy) / fy).ravel()
    if model == "pinhole":
        return np.stack([mx, my, np.ones_like(mx)], 1)
    r2 = mx ** 2 + my ** 2
    mz = (1 - alpha ** 2 * r2) / (alpha * np.sqrt(1 - (2 * alpha - 1) * r2) + 1 - alpha)
    s = (mz * xi + np.sqrt(mz ** 2 + (1 - xi ** 2) * r2)) / (mz ** 2 + r2)
    ray = np.stack([s * mx, s * my, s * mz - xi], 1)
    return ray / ray[:, 2:3]


def project_np(P, cam, model):
    fx, fy, cx, cy, xi, alpha = cam
    x, y, z = P.T
    if model == "pinhole":
        den = z
    else:
        d1 = np.sqrt(x * x + y * y + z * z)
        k = xi * d1 + z
        den = alpha * np.sqrt(x * x + y * y + k * k) + (1 - alpha) * k
    return np.stack([fx * x / den + cx, fy * y / den + cy], 1)


def bilinear(img, uv):
    H, W = img.shape
    u, v = uv[:, 0], uv[:, 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    u0c, v0c = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
    return ((1 - a) * (1 - b) * img[v0c, u0c] + a * (1 - b) * img[v0c, u0c + 1]
            + (1 - a) * b * img[v0c + 1, u0c] + a * b * img[v0c + 1, u0c + 1])


def cam_of(root: Path):
    man = json.loads((root / "manifest.json").read_text())
    K = np.loadtxt(root / "cam.txt")
    model = man["camera"]
    xi, alpha = (man["xi"], man["alpha"]) if model == "double_sphere" else (0.0, 0.0)
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], xi, alpha]), model


# ---------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The tracers' tensors are per-ray vectors: on a shared 2-core box, extra intra-op threads only
    contend (the renderer itself runs single-threaded, see render._torch_threads)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def cli_render(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "phantom"
    rc = main(["data", "phantom", "--out", str(out), "--sequences", "2", "--frames", "20", "--size", "64",
               "--quiet"])
    assert rc == 0
    return out


def _small(tmp_path_factory, name, **kw):
    opts = PhantomOptions(sequences=1, frames=3, size=64, **kw)
    out = tmp_path_factory.mktemp(name)
    render_dataset(out, opts, progress=False)
    return out


@pytest.fixture(scope="module")
def ds_render(tmp_path_factory):
    return _small(tmp_path_factory, "ds", camera="double_sphere", seed=3)


@pytest.fixture(scope="module")
def albedo_render(tmp_path_factory):
    return _small(tmp_path_factory, "albedo", albedo_only=True, seed=5)


# ---------------------------------------------------------------------------------------------
# layout


def test_cli_writes_the_simcol3d_layout(cli_render):
    root = cli_render
    man = json.loads((root / "manifest.json").read_text())
    assert [s["name"] for s in man["sequences"]] == ["S1", "S2"]
    assert [(s["material"], s["lighting"]) for s in man["sequences"]] == [(1, 1), (2, 1)]
    assert all(s["frames"] == 20 for s in man["sequences"])
    assert man["camera"] == "pinhole" and man["size"] == 64 and man["seed"] == 0
    assert man["splits"] == {"train": ["S1", "S2"], "val": ["S1", "S2"], "test": ["S1", "S2"]}
    assert "version" in man and man["options"]["frames"] == 20
    K = np.loadtxt(root / "cam.txt")
    np.testing.assert_allclose(K, [[32, 0, 31.5], [0, 32, 31.5], [0, 0, 1]])  # 90 deg FOV
    for name in ("S1", "S2"):
        folder = root / f"Frames_{name}"
        names = sorted(p.name for p in folder.iterdir())
        assert names == sorted([f"FrameBuffer_{i:04d}.png" for i in range(20)] + [f"Depth_{i:04d}.png" for i in range(20)])
        rgb = read_png(folder / "FrameBuffer_0007.png")
        assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8
        assert rgb.std() > 5  # an image, not a flat fill
        dep = read_png(folder / "Depth_0007.png")
        assert dep.shape == (64, 64, 1) and dep.dtype == np.uint16
        assert 0 < dep.min() and dep.max() <= 65280
        pos = np.loadtxt(root / f"SavedPosition_{name}.txt")
        quat = np.loadtxt(root / f"SavedRotationQuaternion_{name}.txt")
        assert pos.shape == (20, 3) and quat.shape == (20, 4)
        np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1, atol=1e-6)
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert np.all((steps > 0.05) & (steps < 0.5))  # ~0.2 cm per frame
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no temp leftovers


def test_depth_is_capped_at_20cm_and_lumen_is_the_far_end(cli_render):
    _, depth, _, _ = read_sequence(cli_render, "S1")
    assert depth.max() <= 20.0 + 1e-9
    for d in depth[::5]:
        far = d >= np.percentile(d, 95)
        # the deepest 5% is one compact region (the lumen), deeper than 5 cm
        assert d[far].min() > 5.0
        assert d[~far].min() < 3.0


def test_readers_accept_it(cli_render):
    from softennet.data.readers import read_phantom

    seqs = read_phantom(cli_render)
    assert [s.name for s in seqs] == ["S1", "S2"] and all(len(s) == 20 for s in seqs)
    _, _, poses, _ = read_sequence(cli_render, "S1")
    np.testing.assert_allclose(seqs[0].poses, poses, atol=1e-6)


def test_data_info_prints_counts(cli_render, capsys):
    assert main(["data", "info", str(cli_render), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["layout"] == "phantom" and info["sequences"] == 2 and info["frames"] == 40


# ---------------------------------------------------------------------------------------------
# determinism, refusal, cache


def _bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_options_give_identical_bytes(tmp_path):
    opts = PhantomOptions(sequences=2, frames=3, size=32, seed=7)
    render_dataset(tmp_path / "a", opts, progress=False)
    render_dataset(tmp_path / "b", opts, progress=False)
    a, b = _bytes(tmp_path / "a"), _bytes(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) == 2 * 6 + 2 * 2 + 2
    assert all(a[k] == b[k] for k in a)
    render_dataset(tmp_path / "c", PhantomOptions(sequences=2, frames=3, size=32, seed=8), progress=False)
    c = _bytes(tmp_path / "c")
    assert c["Frames_S1/FrameBuffer_0000.png"] != a["Frames_S1/FrameBuffer_0000.png"]


def test_worker_processes_write_the_same_bytes(tmp_path):
    opts = PhantomOptions(sequences=2, frames=2, size=16, seed=9)
    timing: dict = {}
    render_dataset(tmp_path / "one", opts, progress=False, workers=1)
    render_dataset(tmp_path / "two", opts, progress=False, workers=2, timing=timing)
    assert timing["workers"] == 2 and timing["render_s"] > 0 and timing["write_s"] > 0
    a, b = _bytes(tmp_path / "one"), _bytes(tmp_path / "two")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    with pytest.raises(UserError, match="workers=0"):
        render_dataset(tmp_path / "three", opts, progress=False, workers=0)


def test_refuses_non_empty_folder_unless_forced(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    args = ["data", "phantom", "--out", str(out), "--sequences", "3", "--frames", "2", "--size", "32", "--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and str(out) in err and "--force" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    with pytest.raises(OutputNotEmptyError):
        render_dataset(out, PhantomOptions(sequences=1, frames=2, size=32), progress=False)
    assert main(args + ["--force"]) == 0
    assert (out / "Frames_S3").is_dir()
    # a forced smaller render replaces the phantom files, including the now-stale third sequence
    assert main(["data", "phantom", "--out", str(out), "--sequences", "1", "--frames", "2", "--size", "32",
                 "--quiet", "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["notes.txt", "Frames_S1", "SavedPosition_S1.txt", "SavedRotationQuaternion_S1.txt", "cam.txt", "manifest.json"])
    assert (out / "notes.txt").read_text() == "keep me"


def test_ensure_phantom_renders_once_and_reuses(tmp_path):
    opts = PhantomOptions(sequences=1, frames=2, size=32, seed=1)
    path = ensure_phantom(opts, tmp_path, progress=False)
    assert path == tmp_path / options_hash(opts) and (path / "manifest.json").is_file()
    stamp = (path / "manifest.json").stat().st_mtime_ns
    assert ensure_phantom(opts, tmp_path, progress=False) == path
    assert (path / "manifest.json").stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp folders left


def test_options_from_config_and_validation():
    from softennet.config import PhantomConfig

    cfg = PhantomConfig(seed=4, sequences=3, frames=10, size=64, camera="double_sphere", fov_deg=110, xi=0.3,
                        ds_alpha=0.6)
    o = options_from_config(cfg)
    assert (o.seed, o.sequences, o.frames, o.size, o.camera, o.fov, o.xi, o.alpha) == \
        (4, 3, 10, 64, "double_sphere", 110.0, 0.3, 0.6)
    assert options_hash(o) != options_hash(PhantomOptions(**{**o.to_dict(), "seed": 5}))
    with pytest.raises(PhantomOptionsError, match="size=4"):
        PhantomOptions(size=4)
    with pytest.raises(PhantomOptionsError, match="camera='fisheye'"):
        PhantomOptions(camera="fisheye")
    with pytest.raises(PhantomOptionsError, match="materials"):
        PhantomOptions(materials=(1, 4))
    assert splits(["S1", "S2", "S3", "S4"]) == {"train": ["S1", "S2"], "val": ["S3"], "test": ["S4"]}


def test_pinhole_focal_matches_fov():
    cam = camera_vector(PhantomOptions(size=256, fov_deg=60))
    assert cam[0] == pytest.approx(128 / math.tan(math.radians(30)))
    assert cam[2] == pytest.approx(127.5) and cam[4:] == [0.0, 0.0]


def test_quaternion_writer_inverts_kornia_reader():
    from softennet.geometry.pose import quaternion_to_matrix

    rng = np.random.default_rng(0)
    q = rng.standard_normal((50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    back = matrix_to_quaternion_xyzw(R)
    np.testing.assert_allclose(np.abs((back * q).sum(1)), 1, atol=1e-9)  # same rotation (q ~ -q)
    np.testing.assert_allclose(np.stack([quat_to_R(b) for b in back]), R, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# ray casting against a brute-force reference


def _camera_on_centreline(col, s_cam, offset=0.0):
    row = col.at(s_cam)
    R = np.stack([row[colon_mod.N], row[colon_mod.B], row[colon_mod.T]], 1)
    return raycast.camera_window(col, s_cam, R, row[colon_mod.C] + offset * row[colon_mod.N],
                                 extra=march.window_bounds(col))


def _dense_first_exit(win, rays, z_max=30.0, n_z=3001, frame=0):
    """Reference: sample every ray densely (fully converged centreline projection at each sample)
    and return the depth of the first sample outside the tube (inf: none)."""
    zs = torch.linspace(0.0, z_max, n_z).repeat(len(rays))
    d = rays.repeat_interleave(n_z, 0)
    dx, dy = d[:, 0].contiguous(), d[:, 1].contiguous()
    lo = torch.full((len(zs),), float(win.base[frame]))
    hi = torch.full((len(zs),), float(win.base[frame] + win.count[frame] - 1))
    uu = torch.full((len(zs),), float(win.u_cam[frame]))
    for _ in range(25):
        uu = raycast._Local(win, dx, dy, zs, uu, lo, hi, derivatives=False).u_proj
    outside = (raycast._Local(win, dx, dy, zs, uu, lo, hi, derivatives=False).f <= 0).view(len(rays), n_z)
    first = torch.where(outside.any(1), outside.float().argmax(1), torch.full((len(rays),), -1))
    return torch.tensor([z_max * int(j) / (n_z - 1) if j >= 0 else float("inf") for j in first])


def _grid_rays(H, W):
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    return torch.stack([(u.reshape(-1) - (W - 1) / 2) / (W / 2), (v.reshape(-1) - (H - 1) / 2) / (H / 2),
                        torch.ones(H * W)], 1)


@pytest.mark.parametrize("tracer", ["plane_march", "z_march"])
def test_trace_matches_a_dense_march(tracer):
    rng = np.random.default_rng(2)
    col = colon_mod.make_colon(rng, 50.0)
    win = _camera_on_centreline(col, 6.0, offset=0.3)
    H = W = 32
    rays = _grid_rays(H, W)
    valid = torch.ones(H * W, dtype=torch.bool)
    if tracer == "plane_march":
        grid = march.TileGrid(rays, valid, H, W)
        trace = lambda w: march.trace_image(w, grid, 30.0)  # noqa: E731
    else:
        grid = raycast.RayGrid(rays, valid, H, W)
        trace = lambda w: raycast.trace_image(w, grid, 30.0)  # noqa: E731
    hits = trace(win)
    pick = torch.arange(0, H * W, 19)
    ref = _dense_first_exit(win, rays[pick])
    got = hits.depth[pick]
    both = torch.isfinite(ref)
    assert bool((torch.isfinite(got) == both).all())
    err = (got[both] - ref[both]).abs()
    assert float(err.max()) <= 30.0 / 3000 + 1e-4  # within one reference sample
    assert float(hits.normal.norm(dim=1)[hits.hit].sub(1).abs().max()) < 1e-4
    # two frames traced together give the same hits as each alone
    win2 = _camera_on_centreline(col, 9.0)
    both_frames = trace(raycast.stack_windows([win, win2]))
    alone = trace(win2)
    torch.testing.assert_close(both_frames.depth[:H * W], hits.depth)
    torch.testing.assert_close(both_frames.depth[H * W:], alone.depth)
    torch.testing.assert_close(both_frames.s[H * W:], alone.s)


def test_plane_march_agrees_with_the_z_march_on_whole_images():
    """Two independent tracers of the same surface: the plane march (renderer) and the z-march."""
    rng = np.random.default_rng(5)
    col = colon_mod.make_colon(rng, 60.0)
    wins = [_camera_on_centreline(col, s, offset=o) for s, o in ((5.0, 0.4), (11.3, -0.2), (17.8, 0.0))]
    H = W = 48
    rays = _grid_rays(H, W) * torch.tensor([1.3, 1.3, 1.0])  # ~105 degrees across
    valid = torch.ones(H * W, dtype=torch.bool)
    win = raycast.stack_windows(wins)
    new = march.trace_image(win, march.TileGrid(rays, valid, H, W, levels=[16, 4, 2]), 30.0)
    old = raycast.trace_image(win, raycast.RayGrid(rays, valid, H, W), 30.0)
    assert bool((new.hit == old.hit).all()) and float(new.hit.float().mean()) > 0.9
    diff = (new.depth[new.hit] - old.depth[new.hit]).abs()
    assert float(diff.median()) < 1e-4
    # silhouettes of fold tips may flip by a grazing micrometre; nothing else may differ
    assert float((diff > 0.01).float().mean()) < 0.005
    same = diff < 1e-3
    cos = (new.normal[new.hit][same] * old.normal[new.hit][same]).sum(1)
    # the nearest-sample model's normal steps at sample seams on steep fold flanks
    assert float(cos.min()) > 0.99 and float((cos < 0.999).float().mean()) < 0.01
    assert float((new.s[new.hit][same] - old.s[new.hit][same]).abs().max()) < 2e-3


def test_plane_march_hands_edge_on_rays_to_the_z_march():
    """Rays almost perpendicular to the centreline (wide double-sphere corners) use the fallback."""
    rng = np.random.default_rng(4)
    col = colon_mod.make_colon(rng, 50.0)
    win = _camera_on_centreline(col, 8.0, offset=0.2)
    H = W = 8
    rays = _grid_rays(H, W) * torch.tensor([12.0, 12.0, 1.0])  # up to ~86 degrees off the axis
    grid = march.TileGrid(rays, torch.ones(H * W, dtype=torch.bool), H, W, levels=[4])
    handed = []
    real_trace = raycast.trace

    def spy(win_, dirs, *a, **kw):
        handed.append(dirs.shape[0])
        return real_trace(win_, dirs, *a, **kw)

    raycast.trace = spy
    try:
        hits = march.trace_image(win, grid, 30.0)
    finally:
        raycast.trace = real_trace
    assert handed and 0 < handed[0] < H * W  # the corners went to the z-march, the rest did not
    ref = _dense_first_exit(win, rays, z_max=3.0, n_z=1501)
    assert bool(torch.isfinite(ref).all())
    assert float((hits.depth - ref).abs().max()) <= 3.0 / 1500 + 1e-4


# ---------------------------------------------------------------------------------------------
# geometry: ground-truth depth and poses reproduce the other frame


def _geometric_error(root: Path, s: int, t: int) -> float:
    _, depth, poses, _ = read_sequence(root, "S1")
    cam, model = cam_of(root)
    H, W = depth.shape[1:]
    rays = unproject_np(H, W, cam, model)
    d_t = depth[t].ravel()
    keep = d_t < 19.99  # capped pixels carry no geometry
    P_t = rays[keep] * d_t[keep, None]
    T_t2s = np.linalg.inv(poses[s]) @ poses[t]
    P_s = P_t @ T_t2s[:3, :3].T + T_t2s[:3, 3]
    uv = project_np(P_s, cam, model)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1) & (P_s[:, 2] > 0)
    sampled = bilinear(depth[s], uv[inside])
    z = P_s[inside, 2]
    ok = sampled < 19.99
    assert ok.sum() > 0.5 * H * W
    return float(np.median(np.abs(z[ok] - sampled[ok]) / sampled[ok]))


def test_geometric_consistency_pinhole(cli_render):
    assert _geometric_error(cli_render, 5, 6) < 2e-3
    assert _geometric_error(cli_render, 10, 13) < 2e-3


def test_geometric_consistency_double_sphere(ds_render):
    man = json.loads((ds_render / "manifest.json").read_text())
    assert man["camera"] == "double_sphere" and man["xi"] == 0.4 and man["alpha"] == 0.55
    assert _geometric_error(ds_render, 0, 1) < 2e-3
    assert _geometric_error(ds_render, 0, 2) < 2e-3


def test_photometric_warp_in_albedo_mode(albedo_render):
    from softennet.geometry.warp import view_synthesis

    frames, depth, poses, _ = read_sequence(albedo_render, "S1")
    cam, model = cam_of(albedo_render)
    s, t = 0, 2
    T_t2s = torch.from_numpy(np.linalg.inv(poses[s]) @ poses[t]).float()[None]
    I_s = torch.from_numpy(frames[s]).permute(2, 0, 1).float()[None]
    I_t = torch.from_numpy(frames[t]).permute(2, 0, 1).float()[None]
    D_t = torch.from_numpy(depth[t]).float()[None, None]
    out = view_synthesis(I_s, D_t, T_t2s, torch.from_numpy(cam).float()[None], model)
    mask = out["mask"][0, 0] > 0.5
    assert mask.float().mean() > 0.5
    warped = (out["image"] - I_t).abs().mean(1)[0][mask].mean()
    unwarped = (I_s - I_t).abs().mean(1)[0][mask].mean()
    assert float(unwarped) > 0.01  # the camera did move
    assert float(warped) <= 0.25 * float(unwarped)


# ---------------------------------------------------------------------------------------------
# off-centre principal point (a CTM-like wide camera)


def test_centred_options_keep_their_hash():
    """The principal_offset option left the hash (the cache folder) of every centred configuration alone:
    these are the hashes before the option existed."""
    from softennet.config import PhantomConfig

    assert options_hash(PhantomOptions()) == "ea8d146cd4101f58"
    assert options_hash(PhantomOptions(sequences=3, frames=5, size=32, camera="double_sphere", fov_deg=110, xi=0.3,
                                       alpha=0.5)) == "edc24b7f14bbaf87"
    assert options_hash(options_from_config(PhantomConfig())) == "24157768ab606cfc"
    assert "principal_offset" not in PhantomOptions().to_dict()
    shifted = PhantomOptions(principal_offset=[0.05, -0.03])
    assert shifted.principal_offset == (0.05, -0.03) and shifted.to_dict()["principal_offset"] == [0.05, -0.03]
    assert PhantomOptions.from_dict(shifted.to_dict()) == shifted
    assert options_hash(shifted) != options_hash(PhantomOptions())
    cam = camera_vector(PhantomOptions(size=64, principal_offset=(0.1, -0.05)))
    assert cam[2] == pytest.approx(31.5 + 6.4) and cam[3] == pytest.approx(31.5 - 3.2)
    assert cam[0] == pytest.approx(camera_vector(PhantomOptions(size=64))[0])  # the focal length is kept
    cfg = PhantomConfig(principal_offset=(0.08, 0.05))
    assert options_from_config(cfg).principal_offset == (0.08, 0.05)
    for bad in ((0.3, 0.0), (0.0, float("nan")), (0.1,)):
        with pytest.raises(PhantomOptionsError, match="principal_offset"):
            PhantomOptions(principal_offset=bad)


@pytest.fixture(scope="module")
def wide_render(tmp_path_factory):
    """150 deg double sphere (xi 0, alpha 0.3) with its principal point off the centre."""
    return _small(tmp_path_factory, "wide", camera="double_sphere", fov_deg=150.0, xi=0.0, alpha=0.3,
                  principal_offset=(0.08, 0.05), seed=2)


def test_wide_off_centre_double_sphere_renders_consistent_geometry(wide_render):
    from softennet.data.readers import read_phantom
    from softennet.geometry.cameras import unproject

    man = json.loads((wide_render / "manifest.json").read_text())
    assert man["options"]["principal_offset"] == [0.08, 0.05] and man["fov_deg"] == 150.0
    cam, model = cam_of(wide_render)
    assert cam[2] == pytest.approx(31.5 + 0.08 * 64, abs=1e-5) and cam[3] == pytest.approx(31.5 + 0.05 * 64, abs=1e-5)
    seq = read_phantom(wide_render)[0]
    np.testing.assert_allclose(seq.cam, cam, atol=1e-6)
    # the field of view across the image's widest diagonal exceeds 150 deg
    corners = torch.tensor([[[-0.5, -0.5], [63.5, 63.5], [63.5, -0.5], [-0.5, 63.5]]], dtype=torch.float64)
    rays, valid = unproject(corners, torch.tensor(cam)[None], model)
    unit = rays[0] / rays[0].norm(dim=1, keepdim=True)
    assert bool(valid.all())
    assert math.degrees(math.acos(float(unit[0] @ unit[1]))) > 150
    assert _geometric_error(wide_render, 0, 1) < 2e-3
