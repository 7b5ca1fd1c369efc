"""Pseudo-labels: lumen masks from a trained depth run's predictions (docs/method.md#pseudo-labels).

The paper's recipe for video without ground truth: train the depth network alone on the video,
predict the depth of every frame, call lumen what is at or beyond the frame's 95th percentile of
that depth, and train SoftEnNet on the video with those labels. A run's ``data.lumen_labels``
names the depth run; :func:`ensure_pseudo_labels` computes its label set once, from that run's
checkpoint (:func:`softennet.checkpoint.load_run`), over every frame of that run's data, at its
input size, and caches it in that run's directory (:mod:`softennet.data.labels` has the layout).
Later runs with the same rule reuse it.

The rule is :func:`softennet.data.pairs.lumen_from_depth`, the data sets' own. Where the data set
has depth (the phantom, SimCol3D), the manifest also records how the labels agree with the data
set's own labels, per split (``truth_agreement``): the pseudo-labels' IoU against the true lumen.

The set is written into a temporary folder (masks through the atomic image writer, the manifest
last) and renamed into place, so several processes may compute it at once: the first rename wins
and the others' copies are dropped.
"""
from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from softennet.checkpoint import load_run
from softennet.config import Config, config_hash, load_config
from softennet.data import labels as L
from softennet.data import readers as R
from softennet.data.images import write_png
from softennet.data.pairs import (LUMEN_PERCENTILE, load_sequences, lumen_from_depth, resize_image, resize_nearest,
                                  split_sequences)
from softennet.errors import DataError, UserError
from softennet.events import ProgressFn, emit
from softennet.evaluation.metrics import IoUAccumulator, confusion_counts
from softennet.runfiles import atomic_write_json

BATCH = 8  # frames per forward pass
Log = Callable[[str], None]


# ---------------------------------------------------------------------------------------------
# where the labels come from


def resolve_source(cfg: Config) -> Config:
    """``cfg`` with ``data.lumen_labels.run`` and ``run_dir`` filled in where ``from`` is a run
    directory (``softennet train`` outside a sweep); checks a given ``run_dir`` against ``run``.
    A configuration without ``data.lumen_labels`` is returned as it is."""
    lumen_cfg = cfg.data.lumen_labels
    if lumen_cfg is None:
        return cfg
    if lumen_cfg.run_dir is None:
        source = Path(lumen_cfg.from_).expanduser()
        if not (source / "config.yaml").is_file():
            raise UserError(f"data.lumen_labels.from: {lumen_cfg.from_!r} is not a run directory (no config.yaml "
                            "there); outside a sweep it names the run whose depth gives the labels, inside a "
                            "sweep the label of another variant")
        run_id = config_hash(load_config(str(source / "config.yaml")))
        if lumen_cfg.run is not None and lumen_cfg.run != run_id:
            raise UserError(f"data.lumen_labels: {source} holds run {run_id}, expected run {lumen_cfg.run}")
        lumen_cfg = lumen_cfg.model_copy(update={"run": run_id, "run_dir": str(source.resolve())})
        cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"lumen_labels": lumen_cfg})})
    return cfg


def _check_source(run_dir: Path, lumen_cfg) -> None:
    """The predicting run must be finished (its checkpoint is final once ``metrics.json`` exists)."""
    if not (run_dir / "metrics.json").is_file():
        raise DataError(f"{run_dir}: the run that gives the pseudo-labels ({lumen_cfg.from_}) is not finished "
                        "(no metrics.json): train it first")


# ---------------------------------------------------------------------------------------------
# computing a label set


def _predict_depth(model, frames: list[torch.Tensor], device) -> torch.Tensor:
    """(B, H, W) depth in cm of a list of (3, H, W) frames (the model in eval mode, no grad)."""
    with torch.no_grad():
        out = model(torch.stack(frames).to(device))
        return model.depth(out["disp"][0])[:, 0].float().cpu()


class _Agreement:
    """Confusion of the pseudo-labels against the data set's own labels, per sequence."""

    def __init__(self):
        self.counts: dict[str, np.ndarray] = {}

    def add(self, sequence: str, pseudo: torch.Tensor, truth: torch.Tensor) -> None:
        c = confusion_counts(pseudo[None], truth[None], num_classes=2, ignore_index=-1, where="pseudo-labels")[0]
        self.counts[sequence] = self.counts.get(sequence, np.zeros((2, 2), np.int64)) + c

    def by_split(self, splits: dict[str, list]) -> Optional[dict]:
        """{split: {lumen_iou, mean_iou, frames_sequences}} over the sequences that had truth."""
        if not self.counts:
            return None
        out = {}
        for split, seqs in splits.items():
            names = [s.name for s in seqs if s.name in self.counts]
            if not names:
                continue
            acc = IoUAccumulator(num_classes=2)
            for name in names:
                acc.add_confusion(self.counts[name])
            out[split] = {**acc.compute(), "sequences": names}
        return out


def _label_sequence(run, seq: R.Sequence, out: Path, size: tuple[int, int], percentile: float, device,
                    agreement: _Agreement, advance: Callable[[int], None]) -> dict:
    """Write the masks of every frame of ``seq`` into ``out``; return its frame count and lumen fraction."""
    lumen_px, total_px = 0, 0
    for start in range(0, len(seq.frames), BATCH):
        positions = list(range(start, min(start + BATCH, len(seq.frames))))
        frames = [resize_image(torch.from_numpy(R.load_frame(seq, p)).permute(2, 0, 1).contiguous(), size)
                  for p in positions]
        depth = _predict_depth(run.model, frames, device)
        for b, pos in enumerate(positions):
            labels = lumen_from_depth(depth[b], q=percentile)
            if (labels < 0).any():
                raise DataError(f"{run.path}: predicted depth of {seq.frames[pos]} is not finite and positive")
            path = L.mask_path(out, seq.name, seq.frames[pos])
            path.parent.mkdir(parents=True, exist_ok=True)
            write_png(path, L.encode_mask(labels.numpy()))
            lumen_px, total_px = lumen_px + int(labels.sum()), total_px + labels.numel()
            truth = R.load_depth(seq, pos)
            if truth is not None:
                truth_labels = lumen_from_depth(resize_nearest(torch.from_numpy(truth)[None], size)[0],
                                                q=LUMEN_PERCENTILE)
                agreement.add(seq.name, labels, truth_labels)
        advance(len(positions))
    return {"frames": len(seq.frames), "lumen_fraction": lumen_px / max(total_px, 1)}


def compute_pseudo_labels(run_dir: Path, lumen_cfg, out: Path, progress: Optional[ProgressFn] = None,
                          device="cpu") -> dict:
    """Predict every frame of ``run_dir``'s data with its ``lumen_cfg.checkpoint``, write the masks
    into ``out`` (created) and return the manifest (not written: the caller writes it last).
    ``progress``: None, or a callback receiving ``pseudo_labels`` events (frames labelled) and the
    ``decode`` events of reading the data (:mod:`softennet.events`)."""
    run = load_run(run_dir, lumen_cfg.checkpoint, device=device)
    if "depth" not in run.config.model.tasks:
        raise DataError(f"{run_dir}: the run that gives the pseudo-labels has no depth task "
                        f"(tasks {run.config.model.tasks})")
    if lumen_cfg.run is not None and run.meta.config_hash != lumen_cfg.run:
        raise DataError(f"{run.path}: holds run {run.meta.config_hash}, expected run {lumen_cfg.run} "
                        "(data.lumen_labels.run)")
    data_cfg = run.config.data
    seqs, layout, manifest, _ = load_sequences(data_cfg, progress=progress)
    size = (int(data_cfg.height), int(data_cfg.width))
    agreement = _Agreement()
    per_sequence = {}
    total, done = sum(len(s.frames) for s in seqs), 0

    def advance(n: int) -> None:
        nonlocal done
        done += n
        emit(progress, "pseudo_labels", done, total)

    for seq in seqs:
        per_sequence[seq.name] = _label_sequence(run, seq, out, size, lumen_cfg.percentile, device, agreement,
                                                 advance)
    splits = split_sequences(seqs, data_cfg, layout, manifest)
    return {"format": L.FORMAT, **L.rule_key(lumen_cfg), "run": run.meta.config_hash,
            "epochs_completed": run.meta.epochs_completed, "global_step": run.meta.global_step,
            "size": list(size), "camera_model": seqs[0].model if seqs else None, "layout": layout,
            "frames": sum(s["frames"] for s in per_sequence.values()), "sequences": per_sequence,
            "truth_agreement": agreement.by_split(splits), "truth_percentile": LUMEN_PERCENTILE,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def ensure_pseudo_labels(lumen_cfg, progress: Optional[ProgressFn] = None, log: Optional[Log] = None,
                         device="cpu") -> Path:
    """The label folder of ``lumen_cfg`` (``data.lumen_labels`` with ``run_dir`` set), computed on
    first use and reused after (see the module docstring); ``progress`` as
    :func:`compute_pseudo_labels`. Returns the folder."""
    log = log or (lambda msg: None)
    run_dir = L.source_run_dir(lumen_cfg)
    folder = L.labels_folder(run_dir, lumen_cfg)
    if (folder / L.MANIFEST).is_file():
        manifest = L.read_labels_manifest(folder)
        log(f"pseudo-labels: reusing {folder} ({manifest['frames']} frames of run {manifest['run']})")
        return folder
    _check_source(run_dir, lumen_cfg)
    tmp = folder.parent / f".tmp-{folder.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        manifest = compute_pseudo_labels(run_dir, lumen_cfg, tmp, progress=progress, device=device)
        manifest["seconds"] = round(time.perf_counter() - t0, 3)
        atomic_write_json(tmp / L.MANIFEST, manifest)
        try:
            os.rename(tmp, folder)
        except OSError:  # another process renamed its complete copy in first
            if not (folder / L.MANIFEST).is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"pseudo-labels: wrote {manifest['frames']} masks of run {manifest['run']} to {folder} "
        f"in {manifest['seconds']:.1f} s")
    return folder
