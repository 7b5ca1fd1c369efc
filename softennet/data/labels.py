"""Lumen labels from another run: the on-disk form of a pseudo-label set (no torch).

A run whose configuration has ``data.lumen_labels`` trains its lumen task on masks that another
run's depth predictions gave (docs/method.md#pseudo-labels). They are kept in that other run's
directory, one folder per rule::

    <run_dir>/pseudo_labels/<rule hash>/manifest.json            written last: the mark of a complete set
    <run_dir>/pseudo_labels/<rule hash>/<sequence>/<frame>.png   8-bit mask, 255 = lumen, 0 = wall

``<frame>`` is the stem of the frame file the mask belongs to (``FrameBuffer_0007``, or
``frame_000007`` for a decoded video); ``<rule hash>`` (:func:`rule_hash`) covers the rule, its
percentile and the checkpoint that predicted. Masks have the predicting run's input size and are
resized (nearest) to the training size where it differs. :mod:`softennet.training.pseudo` writes them; this
module only knows where they are and how to read them.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Union

import numpy as np

from softennet.data.images import ImageReadError, read_grey
from softennet.errors import DataError
from softennet.runfiles import read_json

LABELS_DIR = "pseudo_labels"
MANIFEST = "manifest.json"
LUMEN_CODE = 255  # 8-bit mask value of a lumen pixel (wall: 0)
FORMAT = "softennet-pseudo-labels/1"


def rule_key(lumen_cfg) -> dict:
    """What makes one label set differ from another of the same run: rule, percentile, checkpoint."""
    return {"rule": lumen_cfg.rule, "percentile": float(lumen_cfg.percentile), "checkpoint": lumen_cfg.checkpoint}


def rule_hash(lumen_cfg) -> str:
    """12 hex digits of :func:`rule_key` (the folder name under ``pseudo_labels/``)."""
    blob = json.dumps(rule_key(lumen_cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def labels_folder(run_dir: Union[str, Path], lumen_cfg) -> Path:
    """``<run_dir>/pseudo_labels/<rule hash>``."""
    return Path(run_dir) / LABELS_DIR / rule_hash(lumen_cfg)


def source_run_dir(lumen_cfg) -> Path:
    """The predicting run's directory (``data.lumen_labels.run_dir``); a :class:`DataError` when unset."""
    if not lumen_cfg.run_dir:
        raise DataError(f"data.lumen_labels: the run {lumen_cfg.from_!r} (id {lumen_cfg.run}) is not located: "
                        "data.lumen_labels.run_dir is unset (a sweep sets it; for 'softennet train', "
                        "give a run directory as data.lumen_labels.from)")
    return Path(lumen_cfg.run_dir)


def mask_path(folder: Path, sequence: str, frame: Union[str, Path]) -> Path:
    """The mask of ``frame`` (a frame file, or its stem) of ``sequence`` in label folder ``folder``."""
    return Path(folder) / sequence / f"{Path(frame).stem}.png"


def encode_mask(labels: np.ndarray) -> np.ndarray:
    """(H, W) labels {0, 1} -> uint8 (H, W) {0, :data:`LUMEN_CODE`}."""
    labels = np.asarray(labels)
    bad = ~np.isin(labels, (0, 1))
    if bad.any():
        raise ValueError(f"encode_mask: labels must be 0 or 1, got {sorted(set(labels[bad].tolist()))[:5]}")
    return (labels.astype(np.uint8) * LUMEN_CODE)


def decode_mask(codes: np.ndarray, path: Path) -> np.ndarray:
    """uint8 (H, W) {0, 255} -> int64 (H, W) {0, 1}; any other value is a :class:`DataError` naming ``path``."""
    bad = ~np.isin(codes, (0, LUMEN_CODE))
    if bad.any():
        raise DataError(f"{path}: not a lumen mask: values {sorted(set(codes[bad].tolist()))[:5]}, "
                        f"expected 0 (wall) and {LUMEN_CODE} (lumen)")
    return (codes == LUMEN_CODE).astype(np.int64)


def read_labels_manifest(folder: Path) -> dict:
    """``manifest.json`` of a complete label set; a :class:`DataError` naming the folder when it is
    missing (never computed, or its computation did not finish)."""
    folder = Path(folder)
    manifest = read_json(folder / MANIFEST, "pseudo-label manifest")
    if manifest is None:
        raise DataError(f"{folder}: no pseudo-labels here ({MANIFEST} missing): they are computed from the "
                        "predicting run's checkpoint when the run that trains on them starts")
    if manifest.get("format") != FORMAT:
        raise DataError(f"{folder / MANIFEST}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    return manifest


def load_mask(folder: Path, sequence: str, frame: Union[str, Path]) -> np.ndarray:
    """The labels (H, W) int64 {0, 1} of one frame; a :class:`DataError` naming the mask when missing."""
    path = mask_path(folder, sequence, frame)
    if not path.is_file():
        raise DataError(f"{path}: no pseudo-label for frame {Path(frame).name} of sequence {sequence}: "
                        "the labels were computed on other frames (the predicting run's data must be the "
                        "frames this run trains on)")
    try:
        codes = read_grey(path, bits=(8,))
    except ImageReadError as exc:
        raise DataError(str(exc)) from None
    return decode_mask(codes, path)
