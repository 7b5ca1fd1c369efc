"""Video files as frames: the one video decoder of the project (the FFmpeg binary of imageio-ffmpeg).

No torch here (``softennet predict`` can use it). Two ways to read a video:

- streaming: :func:`iter_frames` yields ``(frame index, uint8 (H, W, 3))`` one frame at a time (a long
  video is never held in memory); :func:`iter_video` is the float form ``softennet predict`` reads;
- the frame cache, for training: :func:`ensure_frame_cache` decodes the frames ``[start, stop)`` of a
  video once into 8-bit RGB PNG files ``frame_NNNNNN.png`` (``NNNNNN`` = the frame's index in the
  video, the name ``softennet predict`` gives it too) under
  ``cache_root/<stem>-<key>/``, where ``key`` hashes the video's resolved path, size in bytes,
  modification time and the decode parameters (range, pixel format, :data:`DECODER_VERSION`). Every
  run, split and data-loader worker then reads single PNG files, and runs on the same video share
  one decode. ``frames.json`` (written last) marks a complete cache; the folder is decoded under a
  temporary name and renamed into place, so racing processes are safe. A changed video (size or
  mtime) gets a new folder; old folders may be deleted at any time.

Frame indices count decoded frames from 0 in presentation order, as FFmpeg delivers them.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional, Union

import numpy as np

from softennet.data.images import write_png
from softennet.errors import DataError
from softennet.events import ProgressFn, emit

VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v", ".wmv")
DECODER_VERSION = 1  # bumped when the cached pixels for the same video and range would change
PIX_FMT = "rgb24"
CACHE_MANIFEST = "frames.json"

PathLike = Union[str, os.PathLike]


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe` reports. ``size`` is (H, W) of the decoded frames; ``frames`` is counted by
    decoding the whole stream (exact, at the cost of one pass); ``fps`` and ``duration_s`` come from
    the container (FFmpeg's header)."""

    path: Path
    frames: int
    size: tuple[int, int]
    fps: float
    duration_s: Optional[float]
    codec: str


def is_video(path: PathLike) -> bool:
    """True for an existing file with a video extension (:data:`VIDEO_EXTS`)."""
    path = Path(path)
    return path.suffix.lower() in VIDEO_EXTS and path.is_file()


def frame_name(index: int) -> str:
    """File stem of video frame ``index``: ``frame_000012`` (the cache and ``softennet predict`` agree)."""
    return f"frame_{index:06d}"


def _last_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[-1] if text else type(exc).__name__


def _open(path: Path):
    """(FFmpeg header dict, generator of raw rgb24 frames); errors name the file."""
    import imageio_ffmpeg

    if not path.is_file():
        raise DataError(f"{path}: video file not found")
    reader = imageio_ffmpeg.read_frames(str(path), pix_fmt=PIX_FMT)
    try:
        meta = next(reader)
    except (OSError, RuntimeError, StopIteration) as exc:
        reader.close()
        raise DataError(f"{path}: unreadable video: {_last_line(exc)}") from None
    return meta, reader


def probe(path: PathLike) -> VideoInfo:
    """Frames, size and frame rate of a video (see :class:`VideoInfo`)."""
    import imageio_ffmpeg

    path = Path(path)
    meta, reader = _open(path)
    reader.close()
    try:
        n, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    except (OSError, RuntimeError) as exc:
        raise DataError(f"{path}: cannot count the video's frames: {_last_line(exc)}") from None
    width, height = meta["size"]
    duration = meta.get("duration")
    return VideoInfo(path=path, frames=int(n), size=(int(height), int(width)), fps=float(meta.get("fps") or 0.0),
                     duration_s=float(duration) if duration else None, codec=str(meta.get("codec", "")))


def frame_count(path: PathLike) -> Optional[int]:
    """Number of frames, or None when it cannot be counted (a progress-bar hint only)."""
    try:
        return probe(path).frames
    except DataError:
        return None


def iter_frames(path: PathLike, start: int = 0, stop: Optional[int] = None) -> Iterator[tuple[int, np.ndarray]]:
    """Decode frames ``start <= index < stop`` (``stop`` None: to the end) one at a time.

    Yields ``(index, uint8 (H, W, 3) RGB)``; the array is a fresh copy. Frames before ``start`` are
    decoded and dropped (exact for any frame rate, variable ones included). The file is opened at the
    call (a bad file raises DataError at once); decoding errors name the file and the frame; a video
    without frames raises DataError.
    """
    return _open_frames(Path(path), start, stop)[1]


def _open_frames(path: Path, start: int, stop: Optional[int]) -> tuple[dict, Iterator[tuple[int, np.ndarray]]]:
    """(FFmpeg header, the generator of :func:`iter_frames`)."""
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"iter_frames: need 0 <= start < stop, got start={start}, stop={stop}")
    meta, reader = _open(path)
    return meta, _stream(path, meta, reader, start, stop)


def _stream(path: Path, meta: dict, reader, start: int, stop: Optional[int]) -> Iterator[tuple[int, np.ndarray]]:
    width, height = meta["size"]
    index = 0
    try:
        for buf in reader:
            if stop is not None and index >= stop:
                break
            if index >= start:
                yield index, np.frombuffer(buf, dtype=np.uint8).reshape(height, width, 3).copy()
            index += 1
    except (OSError, RuntimeError) as exc:
        raise DataError(f"{path}: video decoding failed at frame {index}: {_last_line(exc)}") from None
    finally:
        reader.close()
    if index == 0:
        raise DataError(f"{path}: the video has no frames")


def iter_video(path: PathLike, label: Optional[str] = None) -> Iterator[tuple[str, str, np.ndarray]]:
    """Every frame as ``(frame_name(i), "<label>#<i>", float32 (H, W, 3) in [0, 1])`` (``softennet predict``);
    ``label`` names the video in the second field (default: ``path`` as given)."""
    label = str(path) if label is None else label
    for i, frame in iter_frames(path):
        yield frame_name(i), f"{label}#{i}", frame.astype(np.float32) / 255.0


# ---------------------------------------------------------------------------------------------
# the frame cache


def cache_key(path: PathLike, start: int = 0, stop: Optional[int] = None) -> str:
    """16 hex digits naming the cache of frames ``[start, stop)`` of ``path`` as it is on disk now."""
    path = Path(path).resolve()
    st = path.stat()
    blob = json.dumps({"path": str(path), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "start": start,
                       "stop": stop, "pix_fmt": PIX_FMT, "decoder": DECODER_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cache_folder(path: PathLike, cache_root: PathLike, start: int = 0, stop: Optional[int] = None) -> Path:
    """``cache_root/<stem>-<cache_key>``: where :func:`ensure_frame_cache` puts these frames."""
    return Path(cache_root).expanduser() / f"{Path(path).stem}-{cache_key(path, start, stop)}"


@dataclass(frozen=True)
class FrameCache:
    """A complete frame cache: ``files[k]`` is the PNG of video frame ``ids[k]`` (consecutive indices)."""

    video: Path
    folder: Path
    ids: list[int]
    files: list[Path]
    size: tuple[int, int]
    fps: float


def _read_cache(folder: Path, video: Path) -> Optional[FrameCache]:
    try:
        man = json.loads((folder / CACHE_MANIFEST).read_text())
        ids = list(range(int(man["start"]), int(man["start"]) + int(man["frames"])))
        size = (int(man["size"][0]), int(man["size"][1]))
        fps = float(man["fps"])
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return None  # missing or unreadable: decode again
    files = [folder / f"{frame_name(i)}.png" for i in ids]
    return FrameCache(video=video, folder=folder, ids=ids, files=files, size=size, fps=fps)


def _decode_into(tmp: Path, video: Path, start: int, stop: Optional[int],
                 advance: Callable[[int], None]) -> None:
    meta, frames = _open_frames(video, start, stop)
    n, size = 0, None
    for i, frame in frames:
        write_png(tmp / f"{frame_name(i)}.png", frame)
        size = frame.shape[:2]
        n += 1
        advance(n)
    if n == 0:
        raise DataError(f"{video}: no frames in data.frame_range [{start}, {stop}) "
                        f"(the video has {frame_count(video)} frames)")
    man = {"video": str(video), "start": start, "frames": n, "size": list(size), "fps": float(meta.get("fps") or 0.0),
           "requested_stop": stop, "pix_fmt": PIX_FMT, "decoder": DECODER_VERSION}
    (tmp / CACHE_MANIFEST).write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")


def ensure_frame_cache(path: PathLike, cache_root: PathLike, start: int = 0, stop: Optional[int] = None,
                       progress: Optional[ProgressFn] = None) -> FrameCache:
    """The frames ``[start, stop)`` of the video ``path`` as PNG files, decoded on first use.

    ``stop`` beyond the end means to the end; a range with no frame raises DataError naming the video
    and its length. While decoding, ``progress`` (None: nothing) receives a ``decode`` event
    (:mod:`softennet.events`; label the video's file name, total None) after each frame. See the
    module docstring for the folder, its key and its crash and race safety.
    """
    video = Path(path)
    if not video.is_file():
        raise DataError(f"{video}: video file not found")
    final = cache_folder(video, cache_root, start, stop)
    done = _read_cache(final, video)
    if done is not None:
        return done
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".tmp-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        _decode_into(tmp, video, start, stop, lambda done: emit(progress, "decode", done, None, video.name))
        _move_into_place(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    done = _read_cache(final, video)
    if done is None:
        raise DataError(f"{final}: frame cache incomplete after decoding {video}")
    return done


def _move_into_place(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` to ``final``; a complete ``final`` made meanwhile by another process wins."""
    try:
        os.rename(tmp, final)
        return
    except OSError:
        pass
    if (final / CACHE_MANIFEST).is_file():
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")  # an incomplete leftover
    os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def write_video(path: PathLike, frames, fps: float = 10.0) -> Path:
    """Encode ``frames`` (an iterable of uint8 (H, W, 3) RGB arrays of one size) as a lossless
    H.264 video (``-crf 0``, 4:4:4 chroma, so decoding gives back the same pixels up to the
    RGB-YUV round trip), atomically: a temporary file beside ``path``, renamed when complete."""
    import imageio_ffmpeg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex[:8]}-{path.name}")
    writer, size, n = None, None, 0
    try:
        for frame in frames:
            frame = np.ascontiguousarray(frame)
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise DataError(f"{path}: frame {n}: expected uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
            if writer is None:
                size = frame.shape[:2]
                writer = imageio_ffmpeg.write_frames(str(tmp), (size[1], size[0]), fps=fps, codec="libx264",
                                                     quality=None, pix_fmt_out="yuv444p", macro_block_size=1,
                                                     output_params=["-crf", "0"])
                writer.send(None)
            elif frame.shape[:2] != size:
                raise DataError(f"{path}: frame {n} is {frame.shape[:2]}, the first was {size}")
            writer.send(frame)
            n += 1
        if writer is None:
            raise DataError(f"{path}: no frames to write")
        writer.close()
        os.replace(tmp, path)
    except BaseException:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return path
