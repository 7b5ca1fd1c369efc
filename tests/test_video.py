"""Video files as data: the decoder, the frame cache, `data info`, frames datasets from a video, a training step."""
import json
import os

import numpy as np
import pytest

from softennet.cli import main
from softennet.data import images as I
from softennet.data import readers as R
from softennet.data import video as V
from softennet.errors import DataError

H, W, N, FPS = 48, 64, 12, 12.5


def _frame(i: int) -> np.ndarray:
    """Frame ``i``: grey level 10 + 20 i plus a horizontal ramp of +-10 (its mean names the frame)."""
    ramp = np.linspace(-10, 10, W)[None, :, None]
    return np.clip(10 + 20 * i + ramp + np.zeros((H, W, 3)), 0, 255).astype(np.uint8)


def write_clip(path, n=N, fps=FPS):
    import imageio_ffmpeg

    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio_ffmpeg.write_frames(str(path), (W, H), fps=fps, quality=10, macro_block_size=16)
    writer.send(None)
    for i in range(n):
        writer.send(_frame(i))
    writer.close()
    return path


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("video") / "clip.mp4")


def _index_of(frame: np.ndarray) -> int:
    return int(round((frame.astype(np.float64).mean() - 10) / 20))


# ----------------------------------------------------------------------------------- decoding


def test_data_info_reports_frames_size_and_fps(clip, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTENNET_CACHE", str(tmp_path))
    assert main(["data", "info", str(clip), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["layout"] == "frames" and info["sequences"] == 1 and info["frames"] == N
    (row,) = info["per_sequence"]
    assert row["name"] == "clip" and row["kind"] == "video" and row["frames"] == N
    assert row["size"] == [H, W] and row["fps"] == pytest.approx(FPS) and row["cam_txt"] is None
    assert main(["data", "info", str(clip)]) == 0
    out = capsys.readouterr().out
    assert f"{N} frames" in out and f"{H}x{W}" in out and "12.5 fps" in out and "set data.camera" in out
    assert R.default_video_cache() == tmp_path / "video" and not list(tmp_path.iterdir())  # nothing decoded
    p = V.probe(clip)
    assert (p.frames, p.size, p.codec) == (N, (H, W), "h264") and p.fps == pytest.approx(FPS)


def test_iter_frames_in_order_and_by_range(clip):
    frames = list(V.iter_frames(clip))
    assert [i for i, _ in frames] == list(range(N))
    assert all(f.shape == (H, W, 3) and f.dtype == np.uint8 for _, f in frames)
    assert [_index_of(f) for _, f in frames] == list(range(N))
    assert np.abs(frames[5][1].astype(int) - _frame(5)).mean() < 2  # lossy codec, close
    part = list(V.iter_frames(clip, 3, 7))
    assert [i for i, _ in part] == [3, 4, 5, 6] and [_index_of(f) for _, f in part] == [3, 4, 5, 6]
    np.testing.assert_array_equal(part[0][1], frames[3][1])
    assert [i for i, _ in V.iter_frames(clip, 10, 99)] == [10, 11]
    names = [(n, s) for n, s, _ in V.iter_video(clip)][:2]
    assert names == [("frame_000000", f"{clip}#0"), ("frame_000001", f"{clip}#1")]
    assert next(V.iter_video(clip, label="clip.mp4"))[1] == "clip.mp4#0"
    frame = next(V.iter_video(clip))[2]
    assert frame.dtype == np.float32 and frame.shape == (H, W, 3)
    np.testing.assert_array_equal(frame, frames[0][1].astype(np.float32) / 255)
    with pytest.raises(ValueError, match="0 <= start < stop"):
        V.iter_frames(clip, 4, 4)


def test_bad_videos_are_named(tmp_path):
    with pytest.raises(DataError, match=f"{tmp_path / 'absent.mp4'}: video file not found"):
        V.probe(tmp_path / "absent.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DataError, match=f"{junk}: unreadable video"):
        list(V.iter_frames(junk))
    assert V.frame_count(junk) is None


# ----------------------------------------------------------------------------------- the frame cache


def test_frame_cache_decodes_once_and_follows_the_file(clip, tmp_path):
    import shutil

    video = tmp_path / "own.mp4"
    shutil.copy(clip, video)
    cache = V.ensure_frame_cache(video, tmp_path / "cache", 2, 10, progress=False)
    assert cache.ids == list(range(2, 10)) and cache.size == (H, W) and cache.fps == pytest.approx(FPS)
    assert [p.name for p in cache.files] == [f"frame_{i:06d}.png" for i in range(2, 10)]
    assert cache.folder == V.cache_folder(video, tmp_path / "cache", 2, 10) and cache.folder.name.startswith("own-")
    decoded = dict(V.iter_frames(video, 2, 10))
    for i, path in zip(cache.ids, cache.files):
        np.testing.assert_array_equal(I.read_image(path), decoded[i])  # PNG is lossless
    stamps = [p.stat().st_mtime_ns for p in cache.files]
    again = V.ensure_frame_cache(video, tmp_path / "cache", 2, 10, progress=False)
    assert again == cache and [p.stat().st_mtime_ns for p in again.files] == stamps  # reused, not decoded
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [cache.folder.name]  # no temp folders
    # another range, or the same file changed on disk, is another cache
    assert V.ensure_frame_cache(video, tmp_path / "cache", 0, None, progress=False).ids == list(range(N))
    st = video.stat()
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    assert V.cache_folder(video, tmp_path / "cache", 2, 10) != cache.folder
    # an incomplete folder (no frames.json) is decoded again
    (cache.folder / V.CACHE_MANIFEST).unlink()
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert V.ensure_frame_cache(video, tmp_path / "cache", 2, 10, progress=False).ids == cache.ids
    with pytest.raises(DataError, match=rf"{video}: no frames in data.frame_range \[12, None\) "
                                        rf"\(the video has {N} frames\)"):
        V.ensure_frame_cache(video, tmp_path / "cache", 12, None, progress=False)
    assert not [p for p in (tmp_path / "cache").iterdir() if p.name.startswith(".")]


# ----------------------------------------------------------------------------------- frames datasets


def test_read_frames_from_a_video_and_a_folder_of_videos(clip, tmp_path):
    import shutil

    root = tmp_path / "videos"
    root.mkdir()
    shutil.copy(clip, root / "b.mp4")
    write_clip(root / "a.mov", n=5)
    (root / "cam.txt").write_text(f"40 0 {W / 2 + 5} 0 40 {H / 2} 0 0 1")
    assert R.detect_layout(root) == "frames" and R.detect_layout(root / "b.mp4") == "frames"
    seqs = R.read_frames(root, frame_range=(1, None), cache_root=tmp_path / "cache", progress=False)
    assert [s.name for s in seqs] == ["a", "b"] and [len(s) for s in seqs] == [4, N - 1]
    b = seqs[1]
    assert b.frame_ids == list(range(1, N)) and b.runs == [list(range(N - 1))] and b.video == root / "b.mp4"
    assert b.image_size == (H, W) and not b.has_depth and b.poses is None and b.model == "pinhole"
    np.testing.assert_allclose(b.cam, [40, 40, W / 2 + 5, H / 2, 0, 0])
    assert _index_of((R.load_frame(b, 0) * 255).round()) == 1
    (single,) = R.read_frames(root / "b.mp4", cache_root=tmp_path / "cache", progress=False,
                              camera=("double_sphere", [40, 40, W / 2 + 5, H / 2, 0.1, 0.5]))
    assert single.name == "b" and len(single) == N and single.model == "double_sphere"  # cam.txt beside it agrees
    (root / "a").mkdir()
    I.write_png(root / "a" / "0.png", _frame(0))
    with pytest.raises(DataError, match=rf"{root}: two sequences are named 'a' "
                                        rf"\({root / 'a'}, {root / 'a.mov'}\); rename one"):
        R.read_frames(root, cache_root=tmp_path / "cache", progress=False)


def test_frames_dataset_from_a_video_trains_one_step(clip, tmp_path, tiny_config):
    from softennet.training.train import train

    cfg = tiny_config(**{
        "data.dataset": "frames", "data.root": str(clip), "data.cache_dir": str(tmp_path / "cache"),
        "data.frame_range": [1, 11], "data.test_sequences": [], "data.width": 64,
        "data.camera": {"model": "double_sphere", "fx": 30, "fy": 30, "cx": 36.0, "cy": 25.0, "xi": 0.2,
                        "alpha": 0.5},
        "train.max_steps_per_epoch": 1})
    metrics = train(cfg, tmp_path / "run", progress=False)
    assert metrics["global_step"] == 1 and metrics["camera_model"] == "double_sphere"
    (folder,) = (tmp_path / "cache" / "video").iterdir()
    assert sorted(p.name for p in folder.glob("*.png")) == [f"frame_{i:06d}.png" for i in range(1, 11)]
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["kind"] == "train"] == [1]
    assert np.isfinite([x["total"] for x in lines if x["kind"] == "train"]).all()
