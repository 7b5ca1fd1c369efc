"""Run an exported SoftEnNet (ONNX) on frames or a video with onnxruntime only (torch is never imported).

Per frame it writes, under ``out_dir``:

- ``depth/<name>.png``: 16-bit depth in the SimCol3D convention, ``code = round(depth_cm / 20 * 65280)``
  (clipped to 65535, i.e. 20.08 cm; stated in ``predict.json``), so the data readers take it back;
  scale-ambiguous like the model's output;
  ``depth/<name>.exr`` (float32 cm, one channel ``Z``) with ``exr=True``;
- ``lumen/<name>.png``: 8-bit mask, 255 = lumen, 0 = wall;
- ``overlay/<name>.png``: the frame with lumen tinted green, the steering origin (white cross), the
  lumen centre (red dot) and the steering direction (yellow line from the origin to the lumen centre);
- one line in ``lumen.csv`` and ``lumen.jsonl`` (see :data:`COLUMNS`).

Conventions (pixel centres at integer coordinates, x = column, y = row, y pointing down):

- lumen centre: centroid of the largest 8-connected lumen region (``skimage.measure``), in the
  ORIGINAL frame's pixels; ``area_px`` its pixel count, ``area_frac`` that over H*W;
- ``confidence``: mean lumen probability over that region's pixels (in [0.5, 1]);
- steering origin ``(o_x, o_y)``: the image centre ``((W-1)/2, (H-1)/2)`` by default, or the camera's
  principal point (``principal_point``, ``--principal-point CX CY``, in the input frames' pixels): the
  point the optical axis goes through, which is where the tip points. On a camera whose principal
  point is off the image centre (a real endoscope's often is), steering from the image centre is
  biased by that shift.
- steering: ``v = (centre_x - o_x, centre_y - o_y)``; ``steer_x, steer_y = v / |v|`` (image
  axes, y down); ``steer_angle_deg = atan2(-v_y, v_x)`` in degrees, in (-180, 180]: 0 = right,
  90 = up, -90 = down, 180 = left (counter-clockwise positive as seen on screen); ``offset_px = |v|``.
  A centre exactly at the origin gives steer 0, 0 and a null angle.
- A frame with no lumen pixel has ``lumen_found = false`` and nulls for every lumen field.

A single-task export works too: a depth-only model gets its lumen from the predicted depth by the
training data's rule (at or above the frame's 95th percentile; confidence null); a lumen-only model
writes no depth.

Frames of another size than the model's input are resized to it (bilinear, anti-aliased when
shrinking) and the outputs mapped back: lumen probability bilinearly, depth through its inverse
(disparity), as evaluation does.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from softennet.bars import progress_bar
from softennet.data.images import ImageReadError, SIMCOL_CM_PER_CODE, encode_depth, read_image, write_exr, write_png
from softennet.data.video import VIDEO_EXTS, frame_count, iter_video
from softennet.errors import DataError, UserError
from softennet.deployment.onnxrt import OnnxModelError, make_session
from softennet.paths import portable_path
from softennet.deployment.pipeline import percentiles_ms, run_stream
from softennet.runfiles import atomic_write_json, natural_key

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".webp", ".tga", ".ppm", ".pgm")
COLUMNS = ("frame", "source", "width", "height", "lumen_found", "centre_x", "centre_y", "area_px",
           "area_frac", "confidence", "steer_x", "steer_y", "steer_angle_deg", "offset_px", "regions")
REFERENCE_COLUMNS = ("gt_lumen_found", "gt_centre_x", "gt_centre_y", "centre_error_px")
LUMEN_PERCENTILE = 95.0  # docs/method.md#samples-and-lumen-labels: lumen = depth at or above the 95th percentile of valid depth


class ModelFileError(OnnxModelError):
    """The model file is not a SoftEnNet export (missing or not ONNX: :class:`OnnxModelError`)."""


# ---------------------------------------------------------------------------------------------
# frames in


def list_frames(folder: Path) -> list[Path]:
    """Image files of ``folder`` in natural order; an empty folder raises DataError naming it.

    A data-set sequence folder (SimCol3D / UCL / phantom: ``FrameBuffer_NNNN.png`` beside
    ``Depth_NNNN.png``) yields only its ``FrameBuffer`` images.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder of frames")
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS),
                   key=natural_key)
    if any("framebuffer" in p.name.lower() for p in files):
        files = [p for p in files if "framebuffer" in p.name.lower()]
    if not files:
        raise DataError(f"{folder}: no frames found (expected image files: {', '.join(IMAGE_EXTS)})")
    stems: dict[str, Path] = {}
    for p in files:
        if p.stem in stems:
            raise DataError(f"{folder}: two frames share the name {p.stem!r} ({stems[p.stem].name}, {p.name}); "
                            "outputs are named by it")
        stems[p.stem] = p
    return files


def to_float_rgb(array: np.ndarray, name: str) -> np.ndarray:
    """(H, W, C) uint8/uint16/float with C = 3 (RGB) or 4 (RGBA, alpha dropped) -> float32 (H, W, 3) in [0, 1]."""
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        got = array.shape[2] if array.ndim == 3 else f"shape {array.shape}"
        raise DataError(f"{name}: expected an RGB or RGBA frame (3 or 4 channels), got {got} channel(s)")
    rgb = array[..., :3]
    if rgb.dtype == np.uint8:
        return rgb.astype(np.float32) / 255.0
    if rgb.dtype == np.uint16:
        return rgb.astype(np.float32) / 65535.0
    if np.issubdtype(rgb.dtype, np.floating):
        return np.clip(rgb.astype(np.float32), 0.0, 1.0)
    raise DataError(f"{name}: unsupported pixel type {rgb.dtype} (expected uint8, uint16 or float)")


def read_frame(path: Path) -> np.ndarray:
    """Read one frame through OpenImageIO: float32 (H, W, 3) in [0, 1]; errors name the file."""
    try:
        array = read_image(path)
    except ImageReadError as exc:
        raise DataError(f"{path}: unreadable frame: {exc}") from None
    return to_float_rgb(np.asarray(array), str(path))


def iter_input(path: Path) -> tuple[Iterator[tuple[str, str, np.ndarray]], Optional[int], str]:
    """Frames of a folder, an image or a video: (iterator of (name, source, float32 (H, W, 3)), count, kind)."""
    path = Path(path)
    if path.is_dir():
        files = list_frames(path)
        return ((p.stem, portable_path(p), read_frame(p)) for p in files), len(files), "folder"
    if not path.exists():
        raise DataError(f"{path}: input not found (expected a folder of frames or a video file)")
    if path.suffix.lower() in VIDEO_EXTS:
        return iter_video(path, portable_path(path)), frame_count(path), "video"
    if path.suffix.lower() in IMAGE_EXTS:
        return iter([(path.stem, portable_path(path), read_frame(path))]), 1, "image"
    raise DataError(f"{path}: not a folder of frames, an image or a video ({', '.join(VIDEO_EXTS)})")


def resize_image(image: np.ndarray, height: int, width: int, order: int = 1) -> np.ndarray:
    """Resize (H, W[, C]) to (height, width) as float32: ``order`` 1 = bilinear, anti-aliased when
    shrinking; 0 = nearest (no smoothing: label-like maps); identity when the size is already right."""
    from skimage.transform import resize

    if image.shape[:2] == (height, width):
        return image
    shrink = height < image.shape[0] or width < image.shape[1]
    out = resize(image, (height, width) + image.shape[2:], order=order, mode="edge",
                 anti_aliasing=shrink and order > 0, preserve_range=True)
    return out.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the model


@dataclass
class OnnxModel:
    """An onnxruntime session on a SoftEnNet export with its fixed input size and depth range."""

    path: Path
    session: object
    height: int
    width: int
    max_depth: float
    min_depth: float
    outputs: tuple[str, ...] = ("depth", "lumen")

    @classmethod
    def load(cls, path: Path, threads: Optional[int] = None, spinning: bool = True) -> "OnnxModel":
        """Open ``path`` (through :func:`softennet.deployment.onnxrt.make_session`) and check it is a
        SoftEnNet export."""
        path = Path(path)
        sess = make_session(path, threads, spinning=spinning)
        inputs = {i.name: i for i in sess.get_inputs()}
        outputs = {o.name for o in sess.get_outputs()}
        if "image" not in inputs or not outputs & {"depth", "lumen"} or outputs - {"depth", "lumen"}:
            raise ModelFileError(f"{path}: not a SoftEnNet export: expected input 'image' and outputs "
                                 f"'depth' and/or 'lumen', got inputs {sorted(inputs)} and outputs {sorted(outputs)}")
        shape = inputs["image"].shape
        if len(shape) != 4 or not all(isinstance(s, int) for s in shape[1:]) or shape[1] != 3:
            raise ModelFileError(f"{path}: input 'image' must be (N, 3, H, W) with fixed H, W; got {shape}")
        meta = sess.get_modelmeta().custom_metadata_map
        return cls(path, sess, int(shape[2]), int(shape[3]),
                   max_depth=float(meta.get("softennet.max_depth_cm", 20.0)),
                   min_depth=float(meta.get("softennet.min_depth_cm", 0.1)),
                   outputs=tuple(n for n in ("depth", "lumen") if n in outputs))

    def run(self, batch: np.ndarray) -> dict[str, np.ndarray]:
        """batch (N, 3, H, W) float32 in [0, 1] -> {"depth": (N, 1, H, W) cm, "lumen": (N, 2, H, W)
        probabilities}, each present when the model has that task."""
        got = self.session.run(list(self.outputs), {"image": np.ascontiguousarray(batch, np.float32)})
        return dict(zip(self.outputs, got))


def depth_back(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Model-size depth (h, w) cm -> (height, width), resized as disparity (1/depth) and inverted back."""
    if depth.shape == (height, width):
        return depth
    disp = resize_image(1.0 / np.maximum(depth, 1e-6), height, width)
    return (1.0 / np.maximum(disp, 1e-12)).astype(np.float32)


def prob_back(prob: np.ndarray, height: int, width: int) -> np.ndarray:
    """Model-size lumen probability (h, w) -> (height, width), bilinearly."""
    if prob.shape == (height, width):
        return prob
    return np.clip(resize_image(prob, height, width), 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# lumen centre and steering


def steering_origin(width: int, height: int, principal_point: Optional[tuple[float, float]] = None) -> tuple[float, float]:
    """Where steering starts, in pixels (x, y): ``principal_point`` when given, else the image centre."""
    if principal_point is None:
        return (width - 1) / 2.0, (height - 1) / 2.0
    return float(principal_point[0]), float(principal_point[1])


def steering(cx: float, cy: float, width: int, height: int,
             principal_point: Optional[tuple[float, float]] = None) -> dict:
    """Unit vector and angle from the steering origin (:func:`steering_origin`) to (cx, cy); see the module doc."""
    ox, oy = steering_origin(width, height, principal_point)
    vx, vy = cx - ox, cy - oy
    norm = math.hypot(vx, vy)
    if norm == 0.0:
        return {"steer_x": 0.0, "steer_y": 0.0, "steer_angle_deg": None, "offset_px": 0.0}
    angle = math.degrees(math.atan2(-vy, vx))
    if angle <= -180.0:  # atan2(-0.0, x < 0) = -180: keep the documented range (-180, 180]
        angle = 180.0
    return {"steer_x": vx / norm, "steer_y": vy / norm, "steer_angle_deg": angle, "offset_px": norm}


def lumen_centre(mask: np.ndarray, prob: Optional[np.ndarray] = None,
                 principal_point: Optional[tuple[float, float]] = None) -> dict:
    """Centre of the largest 8-connected region of ``mask`` (H, W) bool, with area, confidence, steering.

    ``prob`` (H, W): lumen probability, for the confidence (its mean over the region); None -> null.
    ``principal_point`` (x, y) pixels: the steering origin (default: the image centre).
    Returns the lumen fields of :data:`COLUMNS` (nulls and ``lumen_found = False`` for an empty mask).
    """
    from skimage.measure import label, regionprops

    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"lumen_centre: mask must be (H, W), got shape {mask.shape}")
    height, width = mask.shape
    empty = {"lumen_found": False, "centre_x": None, "centre_y": None, "area_px": 0, "area_frac": 0.0,
             "confidence": None, "steer_x": None, "steer_y": None, "steer_angle_deg": None,
             "offset_px": None, "regions": 0}
    if not mask.any():
        return empty
    labels = label(mask, connectivity=2)
    regions = regionprops(labels)
    # largest area; ties broken by the lower label (first in raster order), deterministically
    best = max(regions, key=lambda r: (r.area, -r.label))
    cy, cx = (float(c) for c in best.centroid)
    conf = None
    if prob is not None:
        conf = float(np.asarray(prob)[labels == best.label].mean())
    return {"lumen_found": True, "centre_x": cx, "centre_y": cy, "area_px": int(best.area),
            "area_frac": float(best.area) / (height * width), "confidence": conf,
            **steering(cx, cy, width, height, principal_point), "regions": len(regions)}


def lumen_from_depth(depth: np.ndarray, percentile: float = LUMEN_PERCENTILE) -> np.ndarray:
    """Ground-truth lumen (H, W) bool from depth (H, W) (docs/method.md#samples-and-lumen-labels): valid depth at or above its percentile.

    Valid = finite and > 0 (any units: only the ordering matters).
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape, dtype=bool)
    thr = np.percentile(depth[valid], percentile)
    return valid & (depth >= thr)


# ---------------------------------------------------------------------------------------------
# outputs


def overlay(frame: np.ndarray, mask: np.ndarray, centre: dict,
            principal_point: Optional[tuple[float, float]] = None) -> np.ndarray:
    """uint8 (H, W, 3): frame with lumen tinted green, a cross at the steering origin, lumen centre dot
    and steering line."""
    from skimage.draw import disk, line

    height, width = mask.shape
    img = (np.clip(frame, 0, 1) * 255.0).astype(np.float32)
    green = np.array([0.0, 255.0, 0.0], np.float32)
    img[mask] = 0.6 * img[mask] + 0.4 * green
    img = img.round().astype(np.uint8)
    icx, icy = steering_origin(width, height, principal_point)
    arm = max(2, min(height, width) // 20)
    rr, cc = line(int(round(icy)), int(round(icx)) - arm, int(round(icy)), int(round(icx)) + arm)
    rr2, cc2 = line(int(round(icy)) - arm, int(round(icx)), int(round(icy)) + arm, int(round(icx)))
    for r, c in ((rr, cc), (rr2, cc2)):
        keep = (r >= 0) & (r < height) & (c >= 0) & (c < width)
        img[r[keep], c[keep]] = (255, 255, 255)
    if centre["lumen_found"]:
        x, y = centre["centre_x"], centre["centre_y"]
        r, c = line(int(round(icy)), int(round(icx)), int(round(y)), int(round(x)))
        img[r, c] = (255, 255, 0)
        r, c = disk((y, x), max(1.5, min(height, width) / 40), shape=(height, width))
        img[r, c] = (255, 0, 0)
    return img


def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class _AtomicLines:
    """A text file written line by line into a temp file, renamed over ``path`` on ``commit()``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        fd, self.tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        self.fh = os.fdopen(fd, "w", newline="")

    def write(self, text: str) -> None:
        self.fh.write(text)

    def commit(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        if not self.fh.closed:
            self.fh.close()
        if os.path.exists(self.tmp):
            os.unlink(self.tmp)


def _frame_index(name: str) -> Optional[int]:
    digits = re.findall(r"\d+", name)
    return int(digits[-1]) if digits else None


def reference_depths(folder: Path) -> dict[int, Path]:
    """Depth files of ``folder`` keyed by the last number in their name (``Depth_0012.png`` -> 12)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: reference depth folder not found")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS
             and "depth" in p.name.lower()]
    if not files:
        raise DataError(f"{folder}: no depth images (files named *Depth*) found")
    out = {}
    for p in files:
        idx = _frame_index(p.stem)
        if idx is not None:
            out[idx] = p
    return out


def reference_centre(depth_path: Path, centre: dict, height: int, width: int) -> dict:
    """Ground-truth lumen centre of a depth image (docs/method.md#samples-and-lumen-labels rule, nearest-resized to the frame's
    (height, width)) and its distance in pixels to the predicted ``centre`` (None unless both exist)."""
    gt = np.asarray(read_image(depth_path))[..., 0].astype(np.float64)
    if gt.shape != (height, width):
        gt = resize_image(gt, height, width, order=0)
    gt_c = lumen_centre(lumen_from_depth(gt))
    err = None
    if gt_c["lumen_found"] and centre["lumen_found"]:
        err = math.hypot(centre["centre_x"] - gt_c["centre_x"], centre["centre_y"] - gt_c["centre_y"])
    return {"gt_lumen_found": gt_c["lumen_found"], "gt_centre_x": gt_c["centre_x"],
            "gt_centre_y": gt_c["centre_y"], "centre_error_px": err}


# ---------------------------------------------------------------------------------------------
# one frame


@dataclass
class FramePrediction:
    """One frame's outputs at the frame's own size and its line of ``lumen.csv`` / ``lumen.jsonl``.

    ``frame`` (H, W, 3) float32 in [0, 1] (for the overlay); ``depth`` (H, W) cm or None (lumen-only
    model); ``mask`` (H, W) bool lumen; ``row`` the :data:`COLUMNS` values (and, with reference depth,
    :data:`REFERENCE_COLUMNS`); ``index`` the frame's 0-based position in the input; ``principal_point``
    the steering origin it was given (None: the image centre).
    """

    index: int
    name: str
    frame: np.ndarray
    depth: Optional[np.ndarray]
    mask: np.ndarray
    row: dict
    principal_point: Optional[tuple[float, float]] = None


def frame_prediction(index: int, name: str, source: str, frame: np.ndarray, depth: Optional[np.ndarray],
                     lumen_prob: Optional[np.ndarray],
                     principal_point: Optional[tuple[float, float]] = None) -> FramePrediction:
    """The per-frame step, pure: model-size outputs -> frame-size depth, lumen mask, centre and steering.

    ``depth`` (h, w) cm and ``lumen_prob`` (h, w) lumen probability at the model's size (either may be
    None, not both); ``frame`` (H, W, 3); ``principal_point``: the steering origin (frame pixels, x, y;
    default the image centre). A depth-only model gets its lumen by the training data's rule
    on the predicted depth (no confidence).
    """
    height, width = frame.shape[:2]
    d = depth_back(depth, height, width) if depth is not None else None
    if lumen_prob is not None:
        p = prob_back(lumen_prob, height, width)
        mask = p > 0.5  # = argmax of the two softmax channels
    elif d is not None:
        p, mask = None, lumen_from_depth(d)
    else:
        raise ValueError("frame_prediction: needs the depth or the lumen probability")
    centre = lumen_centre(mask, p, principal_point)
    row = {"frame": name, "source": source, "width": width, "height": height, **centre}
    return FramePrediction(index, name, frame, d, mask, row, principal_point)


class BatchPredictor:
    """``__call__(items)``: items (index, name, source, frame (H, W, 3)) -> one :class:`FramePrediction`
    each, with one onnxruntime call for the batch. Keeps the time inside onnxruntime per batch
    (``inference_s``) and the number of frames with a lumen (``frames_with_lumen``)."""

    def __init__(self, model: OnnxModel, principal_point: Optional[tuple[float, float]] = None):
        self.model = model
        self.principal_point = principal_point
        self.inference_s: list[float] = []
        self.frames_with_lumen = 0

    def __call__(self, items: list[tuple[int, str, str, np.ndarray]]) -> list[FramePrediction]:
        m = self.model
        x = np.stack([resize_image(f, m.height, m.width).transpose(2, 0, 1) for *_, f in items])
        t0 = time.perf_counter()
        out = m.run(x)
        self.inference_s.append(time.perf_counter() - t0)
        preds = []
        for k, (index, name, source, frame) in enumerate(items):
            pred = frame_prediction(index, name, source, frame,
                                    out["depth"][k, 0] if "depth" in out else None,
                                    out["lumen"][k, 1] if "lumen" in out else None, self.principal_point)
            self.frames_with_lumen += bool(pred.row["lumen_found"])
            preds.append(pred)
        return preds


# ---------------------------------------------------------------------------------------------
# reference and files out


class ReferenceScorer:
    """Ground-truth lumen centres from a folder of depth images (``*Depth_NNNN*``), matched to frames by
    the last number in the frame's name, or by the frame index for video; :meth:`score` adds
    :data:`REFERENCE_COLUMNS` to a prediction's row, :meth:`summary` sums them up."""

    def __init__(self, folder: Path, kind: str):
        self.folder = Path(folder)
        self.refs = reference_depths(self.folder)
        self.kind = kind
        self.errors: list[float] = []
        self.agreement = {"missed": 0, "spurious": 0, "both_empty": 0}  # lumen by gt only / model only / neither

    def score(self, pred: FramePrediction) -> None:
        idx = pred.index if self.kind == "video" else _frame_index(pred.name)
        ref_path = self.refs.get(idx) if idx is not None else None
        if ref_path is None:
            raise DataError(f"{self.folder}: no reference depth for frame {pred.name} (index {idx})")
        row = pred.row
        ref = reference_centre(ref_path, row, row["height"], row["width"])
        row.update(ref)
        if ref["centre_error_px"] is not None:
            self.errors.append(ref["centre_error_px"])
        elif ref["gt_lumen_found"]:
            self.agreement["missed"] += 1
        elif row["lumen_found"]:
            self.agreement["spurious"] += 1
        else:
            self.agreement["both_empty"] += 1

    def summary(self) -> dict:
        e = self.errors
        return {"depth_folder": portable_path(self.folder), "frames_compared": len(e),
                "frames_missed": self.agreement["missed"], "frames_spurious": self.agreement["spurious"],
                "frames_both_empty": self.agreement["both_empty"],
                "median_centre_error_px": float(np.median(e)) if e else None,
                "mean_centre_error_px": float(np.mean(e)) if e else None}


class PredictionWriter:
    """Writes each :class:`FramePrediction` under ``out_dir`` (see the module doc): the per-frame PNGs
    (and EXR) at once, the lines of ``lumen.csv`` and ``lumen.jsonl`` into temp files renamed into
    place by :meth:`commit` (:meth:`abort` removes them), so a failed run leaves no half line file.
    :meth:`commit` also removes the per-frame images an earlier call left in ``depth/``, ``lumen/`` and
    ``overlay/`` for frames this call did not write (``removed_stale``), so the folders match the line
    files; a failed call removes nothing."""

    def __init__(self, out_dir: Path, columns: tuple[str, ...], depth: bool, exr: bool = False):
        self.out_dir, self.columns, self.depth, self.exr = Path(out_dir), columns, depth, exr
        for sub in (("depth",) if depth else ()) + ("lumen", "overlay"):
            (self.out_dir / sub).mkdir(parents=True, exist_ok=True)
        self.csv_out = _AtomicLines(self.out_dir / "lumen.csv")
        self.jsonl_out = _AtomicLines(self.out_dir / "lumen.jsonl")
        self._buf = io.StringIO()
        self._csv = csv.writer(self._buf, lineterminator="\n")
        self._csv_line(columns)
        self.written: set[str] = set()
        self.removed_stale = 0

    def _csv_line(self, values) -> None:
        self._buf.seek(0)
        self._buf.truncate()
        self._csv.writerow(values)
        self.csv_out.write(self._buf.getvalue())

    def write(self, pred: FramePrediction) -> None:
        out, name = self.out_dir, pred.name
        self.written.add(name)
        if self.depth and pred.depth is not None:
            write_png(out / "depth" / f"{name}.png", encode_depth(pred.depth)[..., None])
            if self.exr:
                write_exr(out / "depth" / f"{name}.exr", pred.depth.astype(np.float32)[..., None])
        write_png(out / "lumen" / f"{name}.png", (pred.mask.astype(np.uint8) * 255)[..., None])
        write_png(out / "overlay" / f"{name}.png", overlay(pred.frame, pred.mask, pred.row, pred.principal_point))
        self._csv_line([_csv_value(pred.row.get(c)) for c in self.columns])
        self.jsonl_out.write(json.dumps({c: pred.row.get(c) for c in self.columns}) + "\n")

    def commit(self) -> None:
        self.csv_out.commit()
        self.jsonl_out.commit()
        for sub in ("depth", "lumen", "overlay"):
            folder = self.out_dir / sub
            stale = [f for f in folder.glob("*") if f.suffix in (".png", ".exr") and f.stem not in self.written] \
                if folder.is_dir() else []
            for f in stale:
                f.unlink()
            self.removed_stale += len(stale)

    def abort(self) -> None:
        self.csv_out.abort()
        self.jsonl_out.abort()


# ---------------------------------------------------------------------------------------------
# the whole run

LATENCY_DEFINITION = ("per frame: decoding it plus processing its batch (resizing, onnxruntime, lumen "
                      "centre and steering), i.e. from a frame's arrival to its steering when frames "
                      "arrive no faster than they are processed; the time a frame waited in the decode "
                      "queue is queue_wait_ms, writing files is not included")


def predict(model_path: Path, input_path: Path, out_dir: Optional[Path] = None, *, exr: bool = False,
            batch_size: int = 1, reference_depth: Optional[Path] = None, threads: Optional[int] = None,
            progress: bool = True, write: bool = True, queue_size: int = 8,
            principal_point: Optional[tuple[float, float]] = None) -> dict:
    """Run the model on every frame of ``input_path`` and write the outputs listed in the module doc.

    Decoding, inference and writing overlap (:func:`softennet.deployment.pipeline.run_stream`: bounded queues of
    ``queue_size`` frames, output order = input order). ``write=False`` writes no per-frame file and
    measures decoding, inference and steering alone; ``predict.json`` is still written when ``out_dir``
    is given. ``principal_point`` (x, y) in the input frames' pixels: the steering origin (default:
    each frame's centre). ``reference_depth``: a folder of ground-truth depth images (``*Depth_NNNN*``, matched to
    frames by the last number in the name, or the frame index for video); adds ground-truth lumen
    centres (the training data's rule) and the centre error in pixels. Returns the summary of
    ``predict.json``: frames/s, per-frame latency p50/p95 (:data:`LATENCY_DEFINITION`), time in
    onnxruntime per batch.
    """
    if batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {batch_size}")
    if principal_point is not None and not (len(principal_point) == 2 and all(map(math.isfinite, principal_point))):
        raise UserError(f"--principal-point: expected two finite numbers CX CY (pixels), got {principal_point}")
    if write and out_dir is None:
        raise UserError("predict: an output folder (--out) is needed unless nothing is written (--no-write)")
    # onnxruntime's idle threads sleep instead of spinning: the decoder and writer threads share the cores
    model = OnnxModel.load(model_path, threads=threads, spinning=False)
    frames, total, kind = iter_input(Path(input_path))
    scorer = ReferenceScorer(reference_depth, kind) if reference_depth is not None else None
    columns = COLUMNS + (REFERENCE_COLUMNS if scorer is not None else ())
    writer = PredictionWriter(out_dir, columns, "depth" in model.outputs, exr) if write else None
    predictor = BatchPredictor(model, principal_point)
    try:
        with _progress(progress) as bar:
            task = bar.add_task(f"predict {Path(input_path).name}", total=total)
            stats = run_stream(((i, *item) for i, item in enumerate(frames)), predictor,
                               _consumer(scorer, writer), batch_size=batch_size, queue_size=queue_size,
                               on_batch=lambda n: bar.advance(task, n))
        if writer is not None:
            writer.commit()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    summary = _summary(model, Path(input_path), kind, stats, predictor, batch_size, queue_size, write)
    summary["steering_origin"] = ({"x": float(principal_point[0]), "y": float(principal_point[1]),
                                   "source": "the camera's principal point (given)"} if principal_point is not None
                                  else {"source": "image centre ((W-1)/2, (H-1)/2) of each frame"})
    if scorer is not None:
        summary["reference"] = scorer.summary()
    if writer is not None:
        summary["stale_files_removed"] = writer.removed_stale
    if out_dir is not None:
        atomic_write_json(Path(out_dir) / "predict.json", summary)
    return summary


def _consumer(scorer: Optional[ReferenceScorer], writer: Optional[PredictionWriter]):
    """What the writer thread does with each prediction (None: no writer thread)."""
    if scorer is None and writer is None:
        return None

    def consume(pred: FramePrediction) -> None:
        if scorer is not None:
            scorer.score(pred)
        if writer is not None:
            writer.write(pred)

    return consume


def _summary(model: OnnxModel, input_path: Path, kind: str, stats, predictor: BatchPredictor,
             batch_size: int, queue_size: int, write: bool) -> dict:
    timing = stats.summary()
    infer_s = sum(predictor.inference_s)
    return {
        "model": portable_path(model.path), "input": portable_path(input_path), "input_kind": kind, "frames": stats.items,
        "frames_with_lumen": predictor.frames_with_lumen, "seconds": stats.seconds, "fps": timing["fps"],
        "inference_fps": stats.items / infer_s if infer_s > 0 else None,
        "latency_ms": timing["latency_ms"], "latency_definition": LATENCY_DEFINITION,
        "decode_ms": timing["decode_ms"], "processing_ms": timing["processing_ms"],
        "queue_wait_ms": timing["queue_wait_ms"],
        "inference_ms_per_batch": percentiles_ms(predictor.inference_s),
        "batch_size": batch_size, "queue_size": queue_size, "written": write,
        "threads": model.session.get_session_options().intra_op_num_threads,
        "model_input_size": [model.height, model.width],
        "depth_png": {"encoding": "round(depth_cm / 20 * 65280), clipped to 65535 (SimCol3D convention)",
                      "cm_per_code": SIMCOL_CM_PER_CODE, "model_max_depth_cm": model.max_depth,
                      "scale": "ambiguous (relative depth)"},
        "outputs": list(model.outputs),
        "lumen_png": "255 = lumen, 0 = wall",
        "lumen_source": "model" if "lumen" in model.outputs else
                        f"depth-only model: predicted depth >= its {LUMEN_PERCENTILE:g}th percentile (no confidence)",
        "steering": "unit vector (image axes, y down) from the steering origin to the lumen centre; "
                    "angle = atan2(-dy, dx) in degrees: 0 right, 90 up, 180 left, -90 down",
        "confidence": "mean lumen probability over the largest lumen region",
    }


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *a, **k):
        return 0

    def advance(self, *a, **k):
        pass


def _progress(enabled: bool):
    if not enabled:
        return _NoProgress()
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
    return progress_bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
