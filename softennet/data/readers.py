"""Dataset readers: UCL 2019, SimCol3D, the embedded phantom and plain video-frame folders.

Each reader walks a folder and returns a list of :class:`Sequence` records: file lists, poses,
intrinsics and index runs. Pixels are read later, one frame at a time, with :func:`load_frame` and
:func:`load_depth`. Importing this module does not import torch.

Conventions (docs/INTERFACES.md): ``cam = [fx, fy, cx, cy, xi, alpha]`` in pixels of the stored
image with pixel centres at integer coordinates, so a centred principal point is ``(W-1)/2``;
poses are right-handed camera-to-world 4x4 matrices in cm; depth is z-depth in cm.

Layouts (registered in :data:`softennet.registry.DATASETS`, each with its reader and its layout test
``is_<layout>(root)`` below):

- ``ucl2019`` (docs/method.md#ucl-2019): ``C_T{t}_L{l}_{k}_resized/FrameBuffer_NNNN.png`` + ``Depth_NNNN.png``,
  also without the ``C_`` prefix or flattened into the file name
  (``C_T1_L1_1_resized_FrameBuffer_0001.png``). Sequence names are ``T{t}_L{l}_{k}``. Depth is 8- or
  16-bit, ``code / max_code * 20`` cm. No poses. Fixed 90 deg pinhole intrinsics.
- ``simcol3d`` (docs/method.md#simcol3d): ``[SyntheticColon_X/]Frames_<name>/FrameBuffer_NNNN.png`` + ``Depth_NNNN.png``,
  ``SavedPosition_<name>.txt``, ``SavedRotationQuaternion_<name>.txt`` and ``cam.txt`` beside the
  ``Frames_`` folders (or one level up). Sequence names are ``<name>``. 16-bit depth,
  ``code / 65280 * 20`` cm. Unity left-handed poses converted with ``F P F``.
- ``phantom``: the SimCol3D layout plus ``manifest.json`` (``camera``, ``xi``, ``alpha``, ``size``,
  ``sequences``, optional ``splits``), written by :mod:`softennet.data.phantom`.
- ``frames``: a video file, or a folder of image files, video files (one sequence each) and/or
  sub-folders of image files (one sequence each); no depth, no poses. Intrinsics come from a
  ``cam.txt`` beside the frames or from ``data.camera`` (:func:`frames_camera`); videos are decoded
  once into a PNG frame cache (:mod:`softennet.data.video`).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np

from softennet.data import images, video
from softennet.errors import DataError
from softennet.events import ProgressFn, emit
from softennet.registry import CAMERAS, DATASETS, load_target
from softennet.runfiles import natural_key, read_json

FRAME_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr")

_UCL_SEQ = re.compile(r"^(?:C_)?T(\d+)_L(\d+)_(\d+)(?:_resized)?$")
_UCL_FLAT = re.compile(r"^(?:C_)?T(\d+)_L(\d+)_(\d+)(?:_resized)?_(FrameBuffer|Depth)_(\d+)\.png$", re.I)
_FRAME = re.compile(r"^FrameBuffer_(\d+)\.png$", re.I)


@dataclass
class Sequence:
    """One continuous recording.

    Attributes:
        name: sequence name used by splits (``T1_L1_1``, ``S1``, ...).
        frames: frame image files, sorted by frame index.
        depths: matching depth files, or None per frame where the dataset has no depth.
        poses: (N, 4, 4) float64 right-handed camera-to-world poses (cm), or None.
        cam: (6,) float64 ``[fx, fy, cx, cy, xi, alpha]`` for ``image_size``.
        image_size: (H, W) of the stored frames.
        model: ``"pinhole"`` or ``"double_sphere"``.
        runs: lists of positions into ``frames`` whose frame indices are consecutive; a temporal
            neighbour must come from the same run.
        depth_scale: cm per stored depth code (0 when there is no depth).
        frame_ids: the frame index of each file (from its name).
        depth_bits: bit depth the depth files must have (8 or 16), None without depth.
        video: the video file the frames were decoded from (``frames`` only), else None.
    """

    name: str
    frames: list[Path]
    depths: list[Optional[Path]]
    poses: Optional[np.ndarray]
    cam: np.ndarray
    image_size: tuple[int, int]
    model: str = "pinhole"
    runs: list[list[int]] = field(default_factory=list)
    depth_scale: float = 0.0
    frame_ids: list[int] = field(default_factory=list)
    depth_bits: Optional[int] = None
    video: Optional[Path] = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def has_depth(self) -> bool:
        return any(d is not None for d in self.depths)


# ---------------------------------------------------------------------------------------------
# helpers


def runs_from_ids(ids: list[int], step: int = 1) -> list[list[int]]:
    """Split sorted frame indices into runs of consecutive indices; returns positions into ``ids``."""
    runs: list[list[int]] = []
    for pos, idx in enumerate(ids):
        if runs and idx - ids[runs[-1][-1]] == step:
            runs[-1].append(pos)
        else:
            runs.append([pos])
    return runs


def pinhole_fov_cam(height: int, width: int, fov_deg: float = 90.0) -> np.ndarray:
    """Centred pinhole camera with horizontal field of view ``fov_deg`` (square pixels)."""
    f = width / 2 / math.tan(math.radians(fov_deg) / 2)
    return np.array([f, f, (width - 1) / 2, (height - 1) / 2, 0.0, 0.0])


def read_cam_txt(path: Path) -> np.ndarray:
    """``cam.txt``: a 3x3 intrinsic matrix (9 numbers, any whitespace) -> (6,) pinhole cam."""
    try:
        values = [float(v) for v in path.read_text().replace(",", " ").split()]
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read the camera matrix: {exc}") from None
    if len(values) != 9:
        raise DataError(f"{path}: expected a 3x3 intrinsic matrix (9 numbers), got {len(values)} numbers")
    K = np.array(values).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise DataError(f"{path}: not an intrinsic matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, 0.0])


def _read_table(path: Path, cols: int, rows: int) -> np.ndarray:
    """Whitespace/comma separated numbers, ``cols`` per line, at least ``rows`` lines."""
    if not path.is_file():
        raise DataError(f"{path}: pose file is missing")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    try:
        table = np.array([[float(v) for v in ln.replace(",", " ").split()] for ln in lines], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{path}: not a table of numbers: {exc}") from None
    if table.ndim != 2 or table.shape[1] != cols:
        raise DataError(f"{path}: expected {cols} numbers per line")
    if table.shape[0] < rows:
        raise DataError(f"{path}: {table.shape[0]} lines, but the frames need at least {rows}")
    return table


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw -> (N, 3, 3), through :func:`softennet.geometry.pose.quaternion_to_matrix` (kornia)."""
    import torch

    from softennet.geometry.pose import quaternion_to_matrix

    return quaternion_to_matrix(torch.from_numpy(q)).numpy()


def simcol_poses(position_file: Path, rotation_file: Path, frame_ids: list[int]) -> np.ndarray:
    """Right-handed camera-to-world poses (N, 4, 4) from SimCol3D's Unity position/quaternion files.

    Line ``i`` of each file belongs to frame index ``i``. ``P = [R(q) | t]`` is Unity's left-handed
    camera-to-world pose; the right-handed pose is ``F P F`` with ``F = diag(1, -1, 1, 1)`` (docs/method.md#simcol3d).
    """
    need = max(frame_ids) + 1
    t = _read_table(position_file, 3, need)[frame_ids]
    q = _read_table(rotation_file, 4, need)[frame_ids]
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-6):
        bad = int(frame_ids[int(np.argmin(norms))])
        raise DataError(f"{rotation_file}: zero quaternion on line {bad + 1}")
    P = np.zeros((len(frame_ids), 4, 4))
    P[:, :3, :3] = _quat_xyzw_to_matrix(q)
    P[:, :3, 3] = t
    P[:, 3, 3] = 1.0
    f = np.array([1.0, -1.0, 1.0, 1.0])
    return P * f[:, None] * f[None, :]


def _depth_bits(path: Path) -> int:
    arr_dtype = images.read_image(path, allowed=(np.uint8, np.uint16)).dtype
    return 8 if arr_dtype == np.uint8 else 16


def _frame_size(path: Path) -> tuple[int, int]:
    images.read_image(path, allowed=(np.uint8, np.uint16))  # readable, 8/16-bit
    return images.image_size(path)


def verify_sequence(seq: Sequence, advance: Optional[Callable[[], None]] = None) -> None:
    """Read every frame and depth file fully: raises ImageReadError / DataError naming the first bad file."""
    for i in range(len(seq)):
        load_frame(seq, i)
        if seq.depths[i] is not None:
            load_depth(seq, i)
        if advance is not None:
            advance()


def verify_sequences(seqs: list[Sequence], progress: Optional[ProgressFn] = None) -> None:
    """:func:`verify_sequence` over all sequences; ``progress`` (None: nothing) receives a ``verify``
    event (:mod:`softennet.events`) after each frame, labelled with its sequence."""
    total, done = sum(len(s) for s in seqs), 0
    for s in seqs:
        def advance(name=s.name):
            nonlocal done
            done += 1
            emit(progress, "verify", done, total, name)

        verify_sequence(s, advance)


def _finish(seqs: list[Sequence], root: Path, check: str) -> list[Sequence]:
    if check not in ("header", "full", "none"):
        raise ValueError(f"check must be 'header', 'full' or 'none', got {check!r}")
    if not seqs:
        raise DataError(f"{root}: no sequences found")
    if check == "full":
        verify_sequences(seqs)
    return sorted(seqs, key=lambda s: natural_key(s.name))


def _pair_depths(frames: list[Path], depth_for: Callable[[Path], Path]) -> list[Path]:
    depths = []
    for f in frames:
        d = depth_for(f)
        if not d.is_file():
            raise DataError(f"{f}: frame has no depth file (expected {d})")
        depths.append(d)
    return depths


def _check_root(root: Union[str, Path]) -> Path:
    root = Path(root)
    if not root.exists():
        raise DataError(f"{root}: data folder does not exist")
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    return root


# ---------------------------------------------------------------------------------------------
# UCL 2019


def _ucl_name(t: str, l: str, k: str) -> str:
    return f"T{int(t)}_L{int(l)}_{int(k)}"


def read_ucl2019(root: Union[str, Path], check: str = "header") -> list[Sequence]:
    """Sequences of the UCL 2019 synthetic colon (docs/method.md#ucl-2019), in any of its three naming forms.

    ``check``: ``"header"`` reads the first frame and depth of each sequence (size, bit depth);
    ``"full"`` reads every file; ``"none"`` only lists files.
    """
    root = _check_root(root)
    groups: dict[str, dict[int, tuple[Path, Optional[Path]]]] = {}
    depth_of: dict[Path, Path] = {}
    for path in sorted(root.rglob("*.png")):
        flat = _UCL_FLAT.match(path.name)
        if flat:
            name = _ucl_name(*flat.group(1, 2, 3))
            kind, idx = flat.group(4), int(flat.group(5))
            if kind.lower() == "framebuffer":
                groups.setdefault(name, {})[idx] = path
                depth_of[path] = path.with_name(re.sub(r"FrameBuffer_", "Depth_", path.name, flags=re.I))
            continue
        m = _FRAME.match(path.name)
        seq = _UCL_SEQ.match(path.parent.name)
        if m and seq:
            name = _ucl_name(*seq.group(1, 2, 3))
            groups.setdefault(name, {})[int(m.group(1))] = path
            depth_of[path] = path.with_name(f"Depth_{m.group(1)}.png")
    seqs = []
    for name, by_id in groups.items():
        ids = sorted(by_id)
        frames = [by_id[i] for i in ids]
        depths = _pair_depths(frames, depth_of.__getitem__)
        size = (0, 0)
        bits: Optional[int] = None
        if check != "none":
            size = _frame_size(frames[0])
            bits = _depth_bits(depths[0])
        else:
            size = images.image_size(frames[0])
        seqs.append(Sequence(
            name=name, frames=frames, depths=list(depths), poses=None,
            cam=pinhole_fov_cam(*size, 90.0), image_size=size, model="pinhole",
            runs=runs_from_ids(ids),
            # 0 when unchecked: load_depth then scales by what each file stores
            depth_scale=images.ucl_cm_per_code(bits) if bits else 0.0,
            frame_ids=ids, depth_bits=bits))
    if not seqs:
        raise DataError(f"{root}: no UCL 2019 frames found (expected C_T<t>_L<l>_<k>_resized/FrameBuffer_NNNN.png, "
                        "T<t>_L<l>_<k>_resized/..., or C_T<t>_L<l>_<k>_resized_FrameBuffer_NNNN.png)")
    return _finish(seqs, root, check)


# docs/method.md#ucl-2019: the split published for SoftEnNet
UCL_TEST = ("T1_L3_2", "T2_L2_3", "T2_L2_4", "T3_L2_1")
UCL_VAL = ("T1_L2_5", "T1_L3_1", "T2_L2_2", "T3_L1_4", "T3_L3_5")


# ---------------------------------------------------------------------------------------------
# SimCol3D and the phantom


def _find_cam_txt(frames_dir: Path, root: Path) -> Path:
    for folder in (frames_dir, frames_dir.parent, root):
        if (folder / "cam.txt").is_file():
            return folder / "cam.txt"
    raise DataError(f"{frames_dir}: no cam.txt beside it, in {frames_dir.parent} or in {root}")


def read_simcol3d(root: Union[str, Path], check: str = "header") -> list[Sequence]:
    """Sequences of the SimCol3D layout (docs/method.md#simcol3d); also the phantom's layout without its manifest."""
    root = _check_root(root)
    dirs = sorted((p for p in [root, *root.rglob("Frames_*")] if p.is_dir() and p.name.startswith("Frames_")),
                  key=natural_key)
    seqs = []
    names: dict[str, Path] = {}
    for d in dirs:
        by_id = {int(m.group(1)): p for p in d.iterdir() if (m := _FRAME.match(p.name))}
        if not by_id:
            continue
        short = d.name[len("Frames_"):]
        name = short if short not in names else f"{d.parent.name}/{short}"
        names[name] = d
        ids = sorted(by_id)
        frames = [by_id[i] for i in ids]
        depths = _pair_depths(frames, lambda f: f.with_name(re.sub(r"FrameBuffer_", "Depth_", f.name, flags=re.I)))
        cam = read_cam_txt(_find_cam_txt(d, root))
        poses = simcol_poses(d.parent / f"SavedPosition_{short}.txt",
                             d.parent / f"SavedRotationQuaternion_{short}.txt", ids)
        if check != "none":
            size = _frame_size(frames[0])
            bits = _depth_bits(depths[0])
            if bits != 16:
                raise images.ImageReadError(f"{depths[0]}: unexpected bit depth: {bits}-bit depth, "
                                            "expected 16-bit (SimCol3D codes / 65280 * 20 cm)")
        else:
            size = images.image_size(frames[0])
        seqs.append(Sequence(
            name=name, frames=frames, depths=list(depths), poses=poses, cam=cam, image_size=size,
            model="pinhole", runs=runs_from_ids(ids), depth_scale=images.SIMCOL_CM_PER_CODE,
            frame_ids=ids, depth_bits=16))
    if not seqs:
        raise DataError(f"{root}: no SimCol3D frames found (expected Frames_<name>/FrameBuffer_NNNN.png)")
    return _finish(seqs, root, check)


def read_manifest(root: Union[str, Path]) -> dict:
    """The phantom's ``manifest.json``, checked for the keys the reader needs."""
    path = Path(root) / "manifest.json"
    man = read_json(path, "phantom manifest", required=True)
    camera = man.get("camera")
    if camera not in CAMERAS:
        raise DataError(f"{path}: key 'camera' must be one of {', '.join(CAMERAS.names())}, got {camera!r}")
    for key in CAMERAS.get(camera).fact("params"):
        if not isinstance(man.get(key), (int, float)):
            raise DataError(f"{path}: key {key!r} must be a number for a {camera} camera, got {man.get(key)!r}")
    splits = man.get("splits")
    if splits is not None:
        if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
            raise DataError(f"{path}: key 'splits' must map split names to lists of sequence names")
        unknown = set(splits) - {"train", "val", "test"}
        if unknown:
            raise DataError(f"{path}: key 'splits' has unknown split names {sorted(unknown)} (expected train, val, test)")
    return man


def read_phantom(root: Union[str, Path], check: str = "header") -> list[Sequence]:
    """The phantom: SimCol3D layout + ``manifest.json`` giving the camera model and its parameters."""
    root = _check_root(root)
    man = read_manifest(root)
    seqs = read_simcol3d(root, check=check)
    listed = man.get("sequences")
    if isinstance(listed, list) and listed:
        names = [s if isinstance(s, str) else s.get("name") if isinstance(s, dict) else None for s in listed]
        found = {s.name for s in seqs}
        missing = [n for n in names if n is not None and n not in found]
        if missing:
            raise DataError(f"{root / 'manifest.json'}: sequences {missing} are listed but have no Frames_<name> folder")
    for s in seqs:
        s.model = man["camera"]
        if CAMERAS.get(s.model).fact("params"):  # xi, alpha: cam[4], cam[5]
            s.cam = s.cam.copy()
            s.cam[4], s.cam[5] = float(man["xi"]), float(man["alpha"])
        size = man.get("size")
        if isinstance(size, int) and check != "none" and s.image_size != (size, size):
            raise DataError(f"{s.frames[0]}: image is {s.image_size}, manifest.json says size {size}")
    return seqs


# ---------------------------------------------------------------------------------------------
# plain frames: image folders and video files


CameraSpec = tuple  # (model, [fx, fy, cx, cy, xi, alpha]) in pixels of the stored frames, e.g. from data.camera
CAM_AGREE_PX = 1e-3  # cam.txt and data.camera agree when fx, fy, cx, cy differ by at most this (pixels)


def _image_files(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_EXTS
                   and not p.name.startswith(".")), key=natural_key)


@dataclass
class FrameSource:
    """One sequence of a ``frames`` data set before any pixel is read.

    name: sequence name (the folder's name, or the video's file stem).
    files: the image files (natural order), empty for a video.
    video: the video file, or None for an image folder.
    cam_dirs: folders searched, in order, for ``cam.txt``.
    """

    name: str
    files: list[Path]
    video: Optional[Path]
    cam_dirs: tuple[Path, ...]

    @property
    def where(self) -> Path:
        """The file or folder to name in messages."""
        return self.video if self.video is not None else self.files[0].parent


def frame_sources(root: Union[str, Path]) -> list[FrameSource]:
    """The sequences of a ``frames`` root, without reading pixels.

    ``root`` is a video file (one sequence), or a folder holding image files (one sequence named
    after the folder), video files (one sequence each, named by file stem) and/or sub-folders of
    image files (one sequence each). ``cam.txt`` is looked for beside the frames (the image folder,
    or the video's folder), then in ``root``.
    """
    root = Path(root)
    if root.is_file() and root.suffix.lower() in video.VIDEO_EXTS:
        return [FrameSource(root.stem, [], root, (root.parent,))]
    root = _check_root(root)
    sources = []
    own = _image_files(root)
    if own:
        sources.append(FrameSource(root.name or "frames", own, None, (root,)))
    entries = sorted((p for p in root.iterdir() if not p.name.startswith(".")), key=natural_key)
    for p in entries:
        if p.is_file() and p.suffix.lower() in video.VIDEO_EXTS:
            sources.append(FrameSource(p.stem, [], p, (root,)))
        elif p.is_dir() and (files := _image_files(p)):
            sources.append(FrameSource(p.name, files, None, (p, root)))
    seen: dict[str, FrameSource] = {}
    for s in sources:
        if s.name in seen:
            raise DataError(f"{root}: two sequences are named {s.name!r} ({seen[s.name].where}, {s.where}); "
                            "rename one")
        seen[s.name] = s
    if not sources:
        raise DataError(f"{root}: no frames found (expected image files {', '.join(FRAME_EXTS)} "
                        f"or video files {', '.join(video.VIDEO_EXTS)})")
    return sources


def find_cam_txt(source: FrameSource) -> Optional[Path]:
    """The first ``cam.txt`` in ``source.cam_dirs``, or None."""
    return next((d / "cam.txt" for d in source.cam_dirs if (d / "cam.txt").is_file()), None)


def frames_camera(source: FrameSource, size: tuple[int, int],
                  camera: Optional[CameraSpec] = None) -> tuple[str, np.ndarray]:
    """(model, cam (6,)) of a frames sequence from its ``cam.txt`` and/or ``data.camera``.

    ``camera``: ``(model, [fx, fy, cx, cy, xi, alpha])`` from the configuration, in pixels of the
    stored frames, or None. With only one of the two, that one is used. With both, ``cam.txt`` (a
    3x3 K: pinhole numbers only) must give the same fx, fy, cx, cy within :data:`CAM_AGREE_PX`
    pixels; the configuration then supplies the model and the double sphere's xi, alpha. When they
    disagree neither wins: DataError naming both. Neither: DataError naming the folder and both
    ways to give intrinsics. A principal point outside the frames is refused (the numbers are then
    almost surely in pixels of another size).
    """
    cam_file = find_cam_txt(source)
    from_file = read_cam_txt(cam_file) if cam_file is not None else None
    if camera is None and from_file is None:
        where = " or ".join(str(d) for d in source.cam_dirs)
        raise DataError(f"{source.where}: no camera intrinsics for these frames: put a cam.txt (3x3 K in pixels "
                        f"of the stored frames) in {where}, or set data.camera (model: {' | '.join(CAMERAS.names())}, "
                        "fx, fy, cx, cy, and xi, alpha for double_sphere)")
    if camera is None:
        model, cam = "pinhole", from_file
    else:
        model, cam = camera[0], np.asarray(camera[1], dtype=np.float64).reshape(6)
        if model not in CAMERAS:
            raise DataError(f"data.camera: model must be one of {', '.join(CAMERAS.names())}, got {model!r}")
        if from_file is not None and np.abs(from_file[:4] - cam[:4]).max() > CAM_AGREE_PX:
            raise DataError(f"{cam_file} and data.camera disagree: cam.txt has fx, fy, cx, cy = "
                            f"{from_file[:4].tolist()}, data.camera has {cam[:4].tolist()}; neither wins: "
                            "remove the cam.txt or data.camera, or make them agree")
    H, W = size
    if not (0 <= cam[2] <= W - 1 and 0 <= cam[3] <= H - 1):
        origin = cam_file if camera is None else "data.camera"
        raise DataError(f"{origin}: principal point (cx, cy) = ({cam[2]:g}, {cam[3]:g}) lies outside the "
                        f"{W}x{H} frames of {source.where}; intrinsics must be in pixels of the stored frames")
    return model, cam


def _frame_slice(n: int, frame_range: Optional[tuple[int, Optional[int]]], where: Path) -> tuple[int, int]:
    """[start, stop) clipped to ``n`` frames; a range with no frame raises DataError."""
    start, stop = (0, None) if frame_range is None else frame_range
    stop = n if stop is None else min(int(stop), n)
    if start >= stop:
        raise DataError(f"{where}: data.frame_range {list(frame_range)} selects no frame of its {n} frames")
    return int(start), stop


def _image_sequence(src: FrameSource, check: str, camera, frame_range) -> Sequence:
    start, stop = _frame_slice(len(src.files), frame_range, src.where)
    files = src.files[start:stop]
    size = _frame_size(files[0]) if check != "none" else images.image_size(files[0])
    model, cam = frames_camera(src, size, camera)
    ids = list(range(start, stop))
    return Sequence(name=src.name, frames=files, depths=[None] * len(files), poses=None, cam=cam, image_size=size,
                    model=model, runs=runs_from_ids(ids), depth_scale=0.0, frame_ids=ids)


def _video_sequence(src: FrameSource, camera, frame_range, cache_root: Path,
                    progress: Optional[ProgressFn]) -> Sequence:
    start, stop = (0, None) if frame_range is None else frame_range
    cache = video.ensure_frame_cache(src.video, cache_root, int(start), stop, progress=progress)
    model, cam = frames_camera(src, cache.size, camera)
    return Sequence(name=src.name, frames=list(cache.files), depths=[None] * len(cache.files), poses=None, cam=cam,
                    image_size=cache.size, model=model, runs=runs_from_ids(cache.ids), depth_scale=0.0,
                    frame_ids=list(cache.ids), video=src.video)


def default_video_cache() -> Path:
    """``<phantom cache root>/video``: where videos are decoded when no cache root is given."""
    # the package loads its renderer (torch) for this name on first access
    from softennet.data.phantom import default_cache_root

    return Path(default_cache_root()) / "video"


def read_frames(root: Union[str, Path], check: str = "header", *,
                camera: Optional[CameraSpec] = None,
                frame_range: Optional[tuple[int, Optional[int]]] = None,
                cache_root: Union[str, Path, None] = None,
                progress: Optional[ProgressFn] = None) -> list[Sequence]:
    """Frames without depth or poses: image folders and video files (see :func:`frame_sources`).

    Intrinsics: :func:`frames_camera` (``cam.txt`` and/or ``camera``). ``frame_range`` ``[start, stop)``
    keeps those frame indices of every sequence (the position in natural order for image folders,
    the decoded frame index for a video; ``stop`` None or past the end: to the end). A video is
    decoded once into PNG files under ``cache_root`` (None: :func:`default_video_cache`) by
    :func:`softennet.data.video.ensure_frame_cache`, whatever ``check`` says. Each sequence is one
    run of consecutive frame indices. ``progress`` (None: nothing) receives the ``decode`` events of
    the videos decoded now (:mod:`softennet.events`).
    """
    sources = frame_sources(root)
    if any(s.video is not None for s in sources):
        cache_root = Path(cache_root).expanduser() if cache_root is not None else default_video_cache()
    seqs = [_video_sequence(s, camera, frame_range, cache_root, progress) if s.video is not None
            else _image_sequence(s, check, camera, frame_range) for s in sources]
    return _finish(seqs, Path(root), check)


def describe_frames(root: Union[str, Path]) -> list[dict]:
    """One summary per sequence of a ``frames`` root without decoding any video into the cache:
    ``name``, ``kind`` (``video`` | ``images``), ``frames``, ``size`` [H, W], ``fps`` (video; None for
    images), ``cam_txt`` (path or None) and ``source`` (the video or folder)."""
    rows = []
    for s in frame_sources(root):
        cam_txt = find_cam_txt(s)
        if s.video is not None:
            info = video.probe(s.video)
            n, size, fps = info.frames, list(info.size), info.fps
        else:
            n, size, fps = len(s.files), list(_frame_size(s.files[0])), None
        rows.append({"name": s.name, "kind": "video" if s.video is not None else "images", "frames": n,
                     "size": size, "fps": fps, "cam_txt": str(cam_txt) if cam_txt else None, "source": str(s.where)})
    return rows


# ---------------------------------------------------------------------------------------------
# layout detection and dispatch


def is_phantom(root: Path) -> bool:
    """The phantom's layout: a folder with ``manifest.json``."""
    return root.is_dir() and (root / "manifest.json").is_file()


def is_simcol3d(root: Path) -> bool:
    """SimCol3D: a ``Frames_<name>`` folder (here or below) holding ``FrameBuffer_NNNN.png``."""
    return root.is_dir() and any(d.is_dir() and d.name.startswith("Frames_")
                                 and any(_FRAME.match(p.name) for p in d.iterdir())
                                 for d in [root, *root.rglob("Frames_*")])


def is_ucl2019(root: Path) -> bool:
    """UCL 2019: ``C_T<t>_L<l>_<k>_resized/FrameBuffer_NNNN.png`` or its flattened file names."""
    return root.is_dir() and any(_UCL_FLAT.match(p.name) or (_FRAME.match(p.name) and _UCL_SEQ.match(p.parent.name))
                                 for p in root.rglob("*.png"))


def is_frames(root: Path) -> bool:
    """Plain frames: a video file, or a folder holding image or video files or folders of images."""
    if root.is_file():
        return root.suffix.lower() in video.VIDEO_EXTS
    entries = [p for p in root.iterdir() if not p.name.startswith(".")]
    return bool(_image_files(root) or any(p.is_file() and p.suffix.lower() in video.VIDEO_EXTS for p in entries)
                or any(_image_files(d) for d in entries if d.is_dir()))


def detect_layout(root: Union[str, Path]) -> str:
    """Name of the layout in ``root``: the first dataset of :data:`softennet.registry.DATASETS` (by
    ``detect_rank``) whose layout test accepts it: ``phantom``, ``simcol3d``, ``ucl2019``, then
    ``frames`` (also a video file, or a folder holding video files)."""
    root = Path(root)
    if not root.is_file():
        root = _check_root(root)
        if not any(not p.name.startswith(".") for p in root.iterdir()):
            raise DataError(f"{root}: data folder is empty")
    for entry in sorted(DATASETS, key=lambda entry: entry.fact("detect_rank")):
        if load_detector(entry.name)(root):
            return entry.name
    if root.is_file():
        raise DataError(f"{root}: not a folder")
    raise DataError(f"{root}: unknown data layout: expected manifest.json (phantom), Frames_<name>/FrameBuffer_NNNN.png "
                    "(SimCol3D), C_T<t>_L<l>_<k>_resized/FrameBuffer_NNNN.png (UCL 2019), or image or video files "
                    f"(frames); known layouts: {', '.join(DATASETS.names())}")


def load_detector(layout: str) -> Callable[[Path], bool]:
    """The layout test ``looks_like(root) -> bool`` registered for ``layout`` (never true without one)."""
    target = DATASETS.get(layout, "layout").fact("detect")
    return (lambda root: False) if target is None else load_target(target)


def read_dataset(root: Union[str, Path], layout: Optional[str] = None, check: str = "header") -> list[Sequence]:
    """Read ``root`` with the reader :data:`softennet.registry.DATASETS` registers for ``layout``
    (detected when None)."""
    layout = layout or detect_layout(root)
    if layout not in DATASETS:
        raise DataError(f"{root}: unknown layout {layout!r}, expected one of {', '.join(DATASETS.names())}")
    return DATASETS.load(layout)(root, check=check)


# ---------------------------------------------------------------------------------------------
# pixels


def load_frame(seq: Sequence, i: int) -> np.ndarray:
    """Frame ``i`` as float32 (H, W, 3) in [0, 1] (RGBA -> RGB, grey -> RGB)."""
    path = seq.frames[i]
    if path.suffix.lower() == ".exr":
        img = images.read_image(path)
        img = np.repeat(img[..., :1], 3, 2) if img.shape[2] < 3 else img[..., :3]
        rgb = np.clip(img, 0, 1).astype(np.float32)
    else:
        rgb = images.to_float(images.read_rgb(path))
    if seq.image_size != (0, 0) and rgb.shape[:2] != tuple(seq.image_size):
        raise DataError(f"{path}: frame is {rgb.shape[:2]}, the sequence's frames are {tuple(seq.image_size)}")
    return rgb


def load_depth(seq: Sequence, i: int) -> Optional[np.ndarray]:
    """Depth of frame ``i`` as float32 (H, W) cm, or None without depth: ``code * depth_scale``, or
    UCL 2019's ``code / max_code * 20`` of the file's bit depth when the scale is unknown (0)."""
    path = seq.depths[i]
    if path is None:
        return None
    bits = (seq.depth_bits,) if seq.depth_bits else (8, 16)
    codes = images.read_grey(path, bits=bits)
    if codes.shape != tuple(seq.image_size):
        raise DataError(f"{path}: depth is {codes.shape}, the sequence's frames are {tuple(seq.image_size)}")
    if seq.depth_scale:
        return images.decode_depth(codes, seq.depth_scale)
    return images.decode_ucl_depth(codes)
