"""Image I/O (OpenImageIO) and the dataset readers, on small fixture folders of every layout."""
import json
import math
import os

import numpy as np
import pytest

from softennet.data import images as I
from softennet.data import readers as R
from softennet.errors import DataError

RNG = np.random.default_rng(0)
S = 12  # fixture image size (px)


def _rgb(h=S, w=S, c=3, dtype=np.uint8):
    return RNG.integers(0, np.iinfo(dtype).max, (h, w, c), endpoint=True).astype(dtype)


# ----------------------------------------------------------------------------------- images


@pytest.mark.parametrize("shape", [(7, 5), (7, 5, 1), (7, 5, 3), (7, 5, 4)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_round_trip(tmp_path, shape, dtype):
    a = RNG.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
    a.flat[0], a.flat[-1] = 0, np.iinfo(dtype).max
    I.write_png(tmp_path / "a.png", a)
    back = I.read_image(tmp_path / "a.png")
    assert back.dtype == dtype
    expected = a if a.ndim == 3 else a[..., None]
    np.testing.assert_array_equal(back, expected)  # (H, W) is not transposed (OIIO 2-D pitfall)
    assert os.listdir(tmp_path) == ["a.png"]  # no temp file left


def test_rgba_drops_alpha_and_grey_expands(tmp_path):
    a = _rgb(c=4)
    a[..., 3] = RNG.integers(0, 256, a.shape[:2])  # arbitrary alpha must not change RGB
    I.write_png(tmp_path / "a.png", a)
    np.testing.assert_array_equal(I.read_rgb(tmp_path / "a.png"), a[..., :3])
    g = _rgb(c=1, dtype=np.uint16)
    I.write_png(tmp_path / "g.png", g)
    np.testing.assert_array_equal(I.read_rgb(tmp_path / "g.png"), np.repeat(g, 3, 2))
    assert I.to_float(np.array([0, 65535], np.uint16)).tolist() == [0.0, 1.0]


def test_exr_round_trip(tmp_path):
    a = RNG.random((6, 9)).astype(np.float32) * 20
    I.write_exr(tmp_path / "d.exr", a)
    back = I.read_image(tmp_path / "d.exr")
    assert back.shape == (6, 9, 1) and back.dtype == np.float32
    np.testing.assert_array_equal(back[..., 0], a)


def test_depth_codec_simcol_scale_round_trip_and_clipping():
    # SimCol3D: 65280 codes per 20 cm, rounded to the nearest code, clipped to the 16-bit range
    code = I.encode_depth(np.array([[0.0, 10.0, 20.0, 20.5, -1.0, np.nan, np.inf]]))
    assert code.dtype == np.uint16 and code.shape == (1, 7)
    assert code[0].tolist() == [0, 32640, 65280, 65535, 0, 0, 65535]
    assert I.encode_depth(np.array([1, 3]) / 128).tolist() == [26, 76]  # ties (25.5, 76.5 codes) to even
    assert I.encode_depth(65535 * 20 / 65280 + 1e-9) == 65535  # the largest code: 20.08 cm
    depth = RNG.random((9, 11)) * 20
    back = I.decode_depth(I.encode_depth(depth))
    assert back.dtype == np.float32 and back.shape == depth.shape
    np.testing.assert_allclose(back, depth, atol=0.5 * 20 / 65280 + 1e-5)  # within half a code
    codes = RNG.integers(0, 65536, (5, 6)).astype(np.uint16)
    np.testing.assert_array_equal(I.encode_depth(I.decode_depth(codes)), codes)  # codes survive
    np.testing.assert_allclose(I.decode_depth(np.array([65280, 32640, 1])), [20.0, 10.0, 20 / 65280], rtol=1e-7)


def test_depth_codec_ucl_max_code_rule():
    # UCL 2019: value / max_code * 20, max_code 255 for 8-bit and 65535 for 16-bit files
    np.testing.assert_allclose(I.decode_ucl_depth(np.array([0, 51, 255], np.uint8)), [0.0, 4.0, 20.0], rtol=1e-7)
    np.testing.assert_allclose(I.decode_ucl_depth(np.array([65535, 13107], np.uint16)), [20.0, 4.0], rtol=1e-7)
    assert I.ucl_cm_per_code(8) == 20 / 255 and I.ucl_cm_per_code(16) == 20 / 65535
    with pytest.raises(ValueError, match="8- or 16-bit"):
        I.ucl_cm_per_code(12)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        I.decode_ucl_depth(np.array([1.0]))


def test_natural_key_orders_numbers_by_value():
    from softennet.runfiles import natural_key

    names = ["frame_10.png", "Frame_2.png", "frame_1.png", "frame_1b.png", "x/S12", "y/S3"]
    assert sorted(names, key=natural_key) == ["frame_1.png", "frame_1b.png", "Frame_2.png", "frame_10.png",
                                              "y/S3", "x/S12"]  # the last path component, case-folded


def test_write_errors(tmp_path):
    with pytest.raises(I.ImageWriteError, match="uint8 or uint16"):
        I.write_png(tmp_path / "f.png", np.zeros((4, 4), np.float32))
    with pytest.raises(I.ImageWriteError, match=r"shape \(4,\)"):
        I.write_png(tmp_path / "f.png", np.zeros(4, np.uint8))
    with pytest.raises(I.ImageWriteError, match="float"):
        I.write_exr(tmp_path / "f.exr", np.zeros((4, 4), np.uint8))
    assert list(tmp_path.iterdir()) == []


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_read_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.png"
    with pytest.raises(I.ImageReadError, match=f"{missing}: image file does not exist"):
        I.read_image(missing)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(I.ImageReadError, match=f"{junk}: cannot read image"):
        I.read_image(junk)
    big = tmp_path / "big.png"
    I.write_png(big, _rgb(40, 40, dtype=np.uint16))
    _truncate(big, 0.6)
    with pytest.raises(I.ImageReadError, match=f"{big}: (truncated|cannot read)"):
        I.read_image(big)
    eight = tmp_path / "eight.png"
    I.write_png(eight, _rgb(c=1))
    with pytest.raises(I.ImageReadError, match=f"{eight}: unexpected bit depth: stored as uint8, expected uint16"):
        I.read_grey(eight, bits=(16,))
    assert issubclass(I.ImageReadError, DataError)


# ----------------------------------------------------------------------------------- fixtures


def _write_ucl(root, form, ids, bits=8, rgba=False, seq=(1, 1, 1)):
    """One UCL 2019 sequence in naming ``form``: 'prefixed', 'bare' or 'flat'. Returns depth codes."""
    t, l, k = seq
    name = f"T{t}_L{l}_{k}_resized"
    dtype = np.uint8 if bits == 8 else np.uint16
    codes = {}
    for i in ids:
        frame, depth = _rgb(c=4 if rgba else 3), _rgb(c=1, dtype=dtype)
        codes[i] = (frame, depth)
        if form == "flat":
            f = root / f"C_{name}_FrameBuffer_{i:04d}.png"
            d = root / f"C_{name}_Depth_{i:04d}.png"
        else:
            folder = root / (f"C_{name}" if form == "prefixed" else name)
            f, d = folder / f"FrameBuffer_{i:04d}.png", folder / f"Depth_{i:04d}.png"
        I.write_png(f, frame)
        I.write_png(d, depth)
    return codes


def _quat_xyzw(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])


def _write_simcol(root, name="S1", n=4, size=S, depth_dtype=np.uint16, colon="SyntheticColon_I"):
    base = root / colon if colon else root
    folder = base / f"Frames_{name}"
    depths = []
    for i in range(n):
        I.write_png(folder / f"FrameBuffer_{i:04d}.png", _rgb(size, size))
        d = RNG.integers(1, 65280 if depth_dtype == np.uint16 else 255, (size, size, 1)).astype(depth_dtype)
        I.write_png(folder / f"Depth_{i:04d}.png", d)
        depths.append(d[..., 0])
    pos = np.array([[0.5 * i, 1.0 + i, -2.0 * i] for i in range(n)])
    quats = np.array([_quat_xyzw([0.3, 1.0, 0.2], 0.1 * i) for i in range(n)])
    np.savetxt(base / f"SavedPosition_{name}.txt", pos)
    np.savetxt(base / f"SavedRotationQuaternion_{name}.txt", quats)
    (base / "cam.txt").write_text(f"{size * 0.48} 0 {(size - 1) / 2}\n0 {size * 0.48} {(size - 1) / 2}\n0 0 1\n")
    return pos, quats, depths


def _rotation(axis, angle):
    """Rodrigues' formula (reference for the kornia path)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ----------------------------------------------------------------------------------- UCL 2019


@pytest.mark.parametrize("form", ["prefixed", "bare", "flat"])
@pytest.mark.parametrize("bits", [8, 16])
def test_ucl2019_forms(tmp_path, form, bits):
    ids = [0, 1, 2, 3, 7, 8, 9]
    codes = _write_ucl(tmp_path, form, ids, bits=bits, rgba=(form == "bare"))
    assert R.detect_layout(tmp_path) == "ucl2019"
    (seq,) = R.read_ucl2019(tmp_path)
    assert seq.name == "T1_L1_1"
    assert seq.frame_ids == ids and seq.runs == [[0, 1, 2, 3], [4, 5, 6]]
    assert seq.poses is None and seq.model == "pinhole" and seq.image_size == (S, S)
    np.testing.assert_allclose(seq.cam, [S / 2, S / 2, (S - 1) / 2, (S - 1) / 2, 0, 0])  # 90 deg FOV
    assert seq.depth_scale == pytest.approx(20 / (255 if bits == 8 else 65535))
    frame, depth = codes[7]
    np.testing.assert_allclose(R.load_frame(seq, 4), frame[..., :3] / 255.0, atol=1e-7)
    max_code = 255 if bits == 8 else 65535
    np.testing.assert_allclose(R.load_depth(seq, 4), depth[..., 0] / max_code * 20, rtol=1e-6)


def test_ucl2019_many_sequences_sorted(tmp_path):
    for seq in [(2, 1, 3), (1, 3, 2), (1, 1, 10), (1, 1, 2)]:
        _write_ucl(tmp_path, "prefixed", [0, 1], seq=seq)
    assert [s.name for s in R.read_dataset(tmp_path)] == ["T1_L1_2", "T1_L1_10", "T1_L3_2", "T2_L1_3"]


def test_ucl2019_missing_depth_names_frame(tmp_path):
    _write_ucl(tmp_path, "prefixed", [0, 1, 2])
    (tmp_path / "C_T1_L1_1_resized" / "Depth_0001.png").unlink()
    frame = tmp_path / "C_T1_L1_1_resized" / "FrameBuffer_0001.png"
    with pytest.raises(DataError, match=f"{frame}: frame has no depth file"):
        R.read_ucl2019(tmp_path)


def test_ucl2019_mixed_bit_depth_names_file(tmp_path):
    _write_ucl(tmp_path, "prefixed", [0, 1, 2], bits=8)
    bad = tmp_path / "C_T1_L1_1_resized" / "Depth_0002.png"
    I.write_png(bad, _rgb(c=1, dtype=np.uint16))
    (seq,) = R.read_ucl2019(tmp_path)  # header check looks at the first depth only
    with pytest.raises(I.ImageReadError, match=f"{bad}: unexpected bit depth"):
        R.load_depth(seq, 2)
    with pytest.raises(I.ImageReadError, match=f"{bad}: unexpected bit depth"):
        R.read_ucl2019(tmp_path, check="full")


def test_truncated_frame_names_file(tmp_path):
    _write_ucl(tmp_path, "prefixed", [0, 1, 2])
    bad = tmp_path / "C_T1_L1_1_resized" / "FrameBuffer_0001.png"
    I.write_png(bad, _rgb(64, 64))
    _truncate(bad, 0.5)
    with pytest.raises(I.ImageReadError, match=str(bad)):
        R.read_ucl2019(tmp_path, check="full")
    (seq,) = R.read_ucl2019(tmp_path)
    with pytest.raises(I.ImageReadError, match=str(bad)):
        R.load_frame(seq, 1)


# ----------------------------------------------------------------------------------- SimCol3D


def test_simcol3d_poses_depth_and_cam(tmp_path):
    pos, quats, depths = _write_simcol(tmp_path, "S1", n=4)
    _write_simcol(tmp_path, "B2", n=3, colon="SyntheticColon_II")
    assert R.detect_layout(tmp_path) == "simcol3d"
    seqs = R.read_simcol3d(tmp_path)
    assert [s.name for s in seqs] == ["B2", "S1"]
    seq = seqs[1]
    assert len(seq) == 4 and seq.runs == [[0, 1, 2, 3]]
    np.testing.assert_allclose(seq.cam, [S * 0.48, S * 0.48, (S - 1) / 2, (S - 1) / 2, 0, 0])
    F = np.diag([1.0, -1.0, 1.0, 1.0])
    for i in range(4):
        P = np.eye(4)
        P[:3, :3] = _rotation([0.3, 1.0, 0.2], 0.1 * i)
        P[:3, 3] = pos[i]
        np.testing.assert_allclose(seq.poses[i], F @ P @ F, atol=1e-6)
        assert np.linalg.det(seq.poses[i][:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(R.load_depth(seq, 2), depths[2] / 65280 * 20, rtol=1e-6)


def test_simcol3d_8bit_depth_rejected(tmp_path):
    _write_simcol(tmp_path, "S1", n=2, depth_dtype=np.uint8, colon=None)
    with pytest.raises(I.ImageReadError, match=f"{tmp_path / 'Frames_S1' / 'Depth_0000.png'}: unexpected bit depth"):
        R.read_simcol3d(tmp_path)


def test_simcol3d_short_pose_file(tmp_path):
    _write_simcol(tmp_path, "S1", n=3, colon=None)
    f = tmp_path / "SavedPosition_S1.txt"
    f.write_text("\n".join(f.read_text().splitlines()[:2]))
    with pytest.raises(DataError, match=f"{f}: 2 lines, but the frames need at least 3"):
        R.read_simcol3d(tmp_path)


# ----------------------------------------------------------------------------------- phantom


def _manifest(root, **kw):
    man = {"camera": "double_sphere", "xi": 0.4, "alpha": 0.55, "size": S, "sequences": ["S1", "S2"]}
    man.update(kw)
    (root / "manifest.json").write_text(json.dumps(man))


def test_phantom_double_sphere(tmp_path):
    _write_simcol(tmp_path, "S1", n=3, colon=None)
    _write_simcol(tmp_path, "S2", n=3, colon=None)
    _manifest(tmp_path, splits={"train": ["S1"], "val": [], "test": ["S2"]})
    assert R.detect_layout(tmp_path) == "phantom"
    seqs = R.read_dataset(tmp_path)
    assert [s.name for s in seqs] == ["S1", "S2"]
    assert all(s.model == "double_sphere" for s in seqs)
    np.testing.assert_allclose(seqs[0].cam[4:], [0.4, 0.55])
    assert seqs[0].poses.shape == (3, 4, 4)


@pytest.mark.parametrize("kw,match", [
    ({"camera": "fisheye"}, "key 'camera' must be one of pinhole, double_sphere, got 'fisheye'"),
    ({"xi": "big"}, "key 'xi' must be a number"),
    ({"sequences": ["S1", "S9"]}, r"sequences \['S9'\] are listed"),
    ({"size": 64}, "manifest.json says size 64"),
    ({"splits": {"training": ["S1"]}}, "unknown split names"),
])
def test_phantom_manifest_errors(tmp_path, kw, match):
    _write_simcol(tmp_path, "S1", n=2, colon=None)
    _write_simcol(tmp_path, "S2", n=2, colon=None)
    _manifest(tmp_path, **kw)
    with pytest.raises(DataError, match=match):
        R.read_phantom(tmp_path)


def test_phantom_manifest_missing_or_corrupt_names_the_file(tmp_path):
    from softennet.runfiles import CorruptFileError, MissingFileError

    _write_simcol(tmp_path, "S1", n=2, colon=None)
    path = tmp_path / "manifest.json"
    with pytest.raises(MissingFileError, match=f"{path}: phantom manifest is missing"):
        R.read_manifest(tmp_path)
    path.write_text('{"camera": "pinhole",')  # cut short
    with pytest.raises(CorruptFileError, match=f"{path}: not valid JSON, expected phantom manifest"):
        R.read_phantom(tmp_path)
    path.write_text('["pinhole"]')
    with pytest.raises(CorruptFileError, match=rf"{path}: expected a JSON object \(phantom manifest\), got a JSON array"):
        R.read_phantom(tmp_path)


# ----------------------------------------------------------------------------------- frames, layouts


def test_frames_folder(tmp_path):
    for i in (10, 2, 1):
        I.write_png(tmp_path / "video" / f"frame{i}.png", _rgb(8, 16, c=4))
    I.write_png(tmp_path / "other" / "a.png", _rgb(8, 16))
    assert R.detect_layout(tmp_path) == "frames"
    (tmp_path / "cam.txt").write_text("8 0 7.5 0 8 3.5 0 0 1")
    seqs = R.read_frames(tmp_path)
    assert [s.name for s in seqs] == ["other", "video"]
    video = seqs[1]
    assert [p.name for p in video.frames] == ["frame1.png", "frame2.png", "frame10.png"]
    assert video.depths == [None] * 3 and video.poses is None and not video.has_depth
    assert video.image_size == (8, 16) and video.runs == [[0, 1, 2]] and video.model == "pinhole"
    np.testing.assert_allclose(video.cam, [8, 8, 7.5, 3.5, 0, 0])  # the root's cam.txt
    assert R.load_depth(video, 0) is None and R.load_frame(video, 0).shape == (8, 16, 3)
    (tmp_path / "video" / "cam.txt").write_text("10 0 7 0 11 4 0 0 1")  # beside the frames: first
    seqs = R.read_frames(tmp_path)
    np.testing.assert_allclose(seqs[1].cam, [10, 11, 7, 4, 0, 0])
    np.testing.assert_allclose(seqs[0].cam, [8, 8, 7.5, 3.5, 0, 0])
    # frame_range [start, stop) keeps those positions of every sequence, with their indices
    (seq,) = R.read_frames(tmp_path / "video", frame_range=(1, None))
    assert [p.name for p in seq.frames] == ["frame2.png", "frame10.png"] and seq.frame_ids == [1, 2]
    assert seq.runs == [[0, 1]]
    (seq,) = R.read_frames(tmp_path / "video", frame_range=(0, 2))
    assert [p.name for p in seq.frames] == ["frame1.png", "frame2.png"] and seq.frame_ids == [0, 1]
    with pytest.raises(DataError, match=rf"{tmp_path / 'other'}: data.frame_range \[1, None\] selects no frame "
                                        "of its 1 frames"):
        R.read_frames(tmp_path, frame_range=(1, None))


def _frames_dir(root, h=8, w=16, n=3):
    for i in range(n):
        I.write_png(root / "seq" / f"{i}.png", _rgb(h, w))
    return root


def test_frames_camera_from_cam_txt_or_config(tmp_path):
    root = _frames_dir(tmp_path)
    ds = ("double_sphere", [9.0, 9.5, 8.0, 3.0, 0.2, 0.6])
    seq = R.read_frames(root, camera=ds)[0]
    assert seq.model == "double_sphere"
    np.testing.assert_allclose(seq.cam, ds[1])
    # a cam.txt with the same fx, fy, cx, cy: the configuration adds the model and xi, alpha
    (root / "seq" / "cam.txt").write_text("9 0 8 0 9.5 3 0 0 1")
    seq = R.read_frames(root, camera=ds)[0]
    assert seq.model == "double_sphere"
    np.testing.assert_allclose(seq.cam, ds[1])
    seq = R.read_frames(root)[0]  # cam.txt alone: pinhole
    assert seq.model == "pinhole"
    np.testing.assert_allclose(seq.cam, [9, 9.5, 8, 3, 0, 0])


def test_frames_camera_errors(tmp_path):
    root = _frames_dir(tmp_path)
    folder = root / "seq"
    with pytest.raises(DataError) as err:
        R.read_frames(root)
    msg = str(err.value)
    assert msg.startswith(f"{folder}: no camera intrinsics for these frames")
    assert f"cam.txt (3x3 K in pixels of the stored frames) in {folder} or {root}" in msg
    assert "data.camera (model: pinhole | double_sphere, fx, fy, cx, cy, and xi, alpha for double_sphere)" in msg
    (folder / "cam.txt").write_text("9 0 8 0 9 3 0 0 1")
    with pytest.raises(DataError) as err:
        R.read_frames(root, camera=("pinhole", [9.0, 9.0, 7.5, 3.0, 0.0, 0.0]))
    msg = str(err.value)
    assert msg.startswith(f"{folder / 'cam.txt'} and data.camera disagree")
    assert "[9.0, 9.0, 8.0, 3.0]" in msg and "[9.0, 9.0, 7.5, 3.0]" in msg and "neither wins" in msg
    (folder / "cam.txt").unlink()
    with pytest.raises(DataError, match=r"data.camera: principal point \(cx, cy\) = \(32, 3\) lies outside the "
                                        rf"16x8 frames of {folder}"):
        R.read_frames(root, camera=("pinhole", [9.0, 9.0, 32.0, 3.0, 0.0, 0.0]))


def test_layout_errors_name_the_folder(tmp_path):
    with pytest.raises(DataError, match=f"{tmp_path / 'absent'}: data folder does not exist"):
        R.detect_layout(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=f"{tmp_path / 'empty'}: data folder is empty"):
        R.detect_layout(tmp_path / "empty")
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "notes.txt").write_text("hello")
    with pytest.raises(DataError, match=f"{tmp_path / 'odd'}: unknown data layout"):
        R.detect_layout(tmp_path / "odd")
    with pytest.raises(DataError, match="no UCL 2019 frames found"):
        R.read_ucl2019(tmp_path / "odd")
    with pytest.raises(DataError, match="no SimCol3D frames found"):
        R.read_simcol3d(tmp_path / "odd")
    with pytest.raises(DataError, match=f"{tmp_path / 'odd'}: no frames found"):
        R.read_frames(tmp_path / "odd")
    assert "image or video files (frames)" in str(pytest.raises(DataError, R.detect_layout, tmp_path / "odd").value)


def test_runs_from_ids():
    assert R.runs_from_ids([0, 1, 2, 5, 6, 9]) == [[0, 1, 2], [3, 4], [5]]
    assert R.runs_from_ids([]) == []
