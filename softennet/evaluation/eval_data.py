"""Evaluate a trained run on another dataset (``softennet eval RUN --data DATASET:ROOT``).

The run's checkpoint predicts the frames of any readable dataset (phantom, SimCol3D, UCL 2019,
frames) with that dataset's own camera model and intrinsics, resized to the run's input size
(``data.height`` x ``data.width``, the camera scaled with the frames). Ground truth is the
dataset's: depth metrics where it has depth, lumen IoU against the lumen its depth gives
(docs/method.md#samples-and-lumen-labels), the photometric diagnostics on its frame pairs.

Which frames (:class:`EvalTarget`): ``split`` ``test`` or ``val`` (the dataset's own split, as
training would use it), or ``all`` (every sequence); ``sequences`` picks sequences by name instead
(every frame of them, or the val rule with ``split: val``). Results go to a folder of the run
(:func:`eval_folder`), never over its own ``metrics.json``::

    <run_dir>/eval/<dataset>-<digest>/metrics.json         the metrics plus what was evaluated
    <run_dir>/eval/<dataset>-<digest>/metrics_frames.csv   one row per frame: sequence, index, values

``<digest>`` covers the data folder (resolved), split, sequences and checkpoint, so each
evaluation has its own folder and evaluating again replaces it.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

from softennet.config import DataConfig
from softennet.errors import DataError, UserError
from softennet.evaluation.frames_csv import FRAMES_FILE, write_frame_table
from softennet.registry import DATASETS
from softennet.runfiles import atomic_write_json, read_json

SPLITS = ("test", "val", "all")
EVAL_DIR = "eval"


@dataclass(frozen=True)
class EvalTarget:
    """What to evaluate on: ``dataset`` (a layout), its ``root`` folder, ``split``, ``sequences``."""

    dataset: str
    root: str
    split: str = "test"
    sequences: Optional[tuple[str, ...]] = None

    def __post_init__(self):
        if self.dataset not in DATASETS:
            raise UserError(f"--data: unknown dataset {self.dataset!r}: expected one of {', '.join(DATASETS.names())} "
                            "(as DATASET:ROOT, e.g. simcol3d:/data/SyntheticColon_I)")
        if self.split not in SPLITS:
            raise UserError(f"--split: expected one of {', '.join(SPLITS)}, got {self.split!r}")
        if self.sequences is not None and not self.sequences:
            raise UserError("--sequences: empty list: expected sequence names, e.g. S1,S2")

    @classmethod
    def parse(cls, text: str, split: str = "test", sequences: Optional[str] = None) -> "EvalTarget":
        """From ``DATASET:ROOT`` (and ``--sequences A,B``)."""
        dataset, sep, root = text.partition(":")
        if not sep or not root:
            raise UserError(f"--data: {text!r}: expected DATASET:ROOT, e.g. simcol3d:/data/SyntheticColon_I")
        names = tuple(n.strip() for n in sequences.split(",") if n.strip()) if sequences is not None else None
        return cls(dataset, root, split, names)

    def resolved_root(self) -> Path:
        return Path(self.root).expanduser().resolve()

    def digest(self, checkpoint: str) -> str:
        blob = json.dumps({"dataset": self.dataset, "root": str(self.resolved_root()), "split": self.split,
                           "sequences": list(self.sequences) if self.sequences else None,
                           "checkpoint": checkpoint}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:8]

    def describe(self) -> str:
        which = ",".join(self.sequences) if self.sequences else f"{self.split} split"
        return f"{self.dataset} ({which})"


def eval_folder(run_dir: Union[str, Path], target: EvalTarget, checkpoint: str = "best") -> Path:
    """``<run_dir>/eval/<dataset>-<digest>/``, where the evaluation of ``run_dir`` on ``target`` goes."""
    return Path(run_dir) / EVAL_DIR / f"{target.dataset}-{target.digest(checkpoint)}"


def read_eval_metrics(run_dir: Union[str, Path], target: EvalTarget, checkpoint: str = "best") -> Optional[dict]:
    """The metrics of an evaluation already made, or None."""
    return read_json(eval_folder(run_dir, target, checkpoint) / "metrics.json", "evaluation metrics")


# ---------------------------------------------------------------------------------------------
# the dataset of a target


def target_dataset(run_cfg, target: EvalTarget, progress=None):
    """The :class:`~softennet.data.pairs.PairDataset` of ``target`` at the run's input size
    (``progress``: the ``decode`` events of a video decoded now, :mod:`softennet.events`)."""
    from softennet.data.pairs import PairDataset, load_sequences

    root = target.resolved_root()
    if not root.exists():
        raise UserError(f"--data: {root}: no such data folder (for {target.dataset})")
    data_cfg = DataConfig(dataset=target.dataset, root=str(root), cache_dir=run_cfg.data.cache_dir,
                          height=run_cfg.data.height, width=run_cfg.data.width, hflip=False,
                          frame_step=run_cfg.data.frame_step)
    seqs, layout, manifest, _ = load_sequences(data_cfg, progress)
    names = [s.name for s in seqs]
    chosen = list(target.sequences) if target.sequences else (names if target.split == "all" else None)
    split = "val" if target.split == "val" else "test"
    if chosen is not None:
        unknown = [n for n in chosen if n not in names]
        if unknown:
            raise UserError(f"--sequences: {root} has no sequence {', '.join(unknown)} (it has {', '.join(names)})")
        data_cfg = data_cfg.model_copy(update={"val_sequences": chosen if split == "val" else [],
                                               "test_sequences": chosen if split == "test" else []})
    return PairDataset(data_cfg, split, sequences=seqs, layout=layout, manifest=manifest)


# ---------------------------------------------------------------------------------------------
# the evaluation


def evaluate_on(run_dir: Union[str, Path], target: EvalTarget, checkpoint: str = "best",
                device: Optional[str] = None, max_frames: Optional[int] = None, progress=None) -> dict:
    """Evaluate ``run_dir``'s ``checkpoint`` on ``target`` and write the results (module docstring).

    Returns the metrics (:func:`softennet.evaluation.metrics.evaluate`'s keys) plus ``dataset``, ``root``,
    ``split``, ``sequences``, ``checkpoint``, ``epochs_completed``, ``global_step``, ``camera_model``,
    ``size`` (the run's input H, W), ``run`` (its id) and ``folder``. ``progress``: None, or a
    callback receiving the ``decode`` and ``eval`` events (:mod:`softennet.events`).
    """
    # torch: loaded when a run is evaluated, so that importing this module (the CLI does) stays light
    from softennet.checkpoint import load_run
    from softennet.device import resolve_device
    from softennet.evaluation.metrics import evaluate_frames, frame_table_rows

    run = load_run(run_dir, checkpoint)
    dev = resolve_device(device or run.config.device)
    run.model.to(dev)
    dataset = target_dataset(run.config, target, progress)
    if len(dataset) == 0:
        raise DataError(f"{target.resolved_root()}: the {target.describe()} has no frames to evaluate")
    frames = evaluate_frames(run.model, dataset, run.config.eval, dev, max_frames=max_frames, progress=progress)
    metrics = {**frames.summary(), "dataset": target.dataset, "root": str(target.resolved_root()),
               "split": target.split, "sequences": [s.name for s in dataset.sequences], "checkpoint": checkpoint,
               "epochs_completed": run.meta.epochs_completed, "global_step": run.meta.global_step,
               "camera_model": dataset.camera_model, "size": [run.config.data.height, run.config.data.width],
               "run": run.meta.config_hash}
    folder = eval_folder(run_dir, target, checkpoint)
    folder.mkdir(parents=True, exist_ok=True)
    write_frame_table(folder / FRAMES_FILE, frame_table_rows(frames, dataset))
    atomic_write_json(folder / "metrics.json", metrics)  # last: its presence means the evaluation is complete
    return {**metrics, "folder": str(folder)}
