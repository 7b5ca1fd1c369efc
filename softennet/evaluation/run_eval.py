"""Evaluating a run directory again: one checkpoint on one split, and a finished run's per-frame table.

- :func:`evaluate_checkpoint` loads ``RUN_DIR/config.yaml`` and a checkpoint (:func:`softennet.checkpoint.load_run`),
  builds the split's dataset from the run's own data configuration and evaluates every frame
  (:func:`softennet.evaluation.metrics.evaluate_frames`): a :class:`RunEvaluation`.
- :func:`write_run_frames` writes its per-frame table (:mod:`softennet.evaluation.frames_csv`) into the run
  directory, under a name that says the split and checkpoint (``metrics_frames.csv`` only for the
  test split with ``best.pt``).
- :func:`ensure_frame_metrics` gives a finished run its ``metrics_frames.csv`` without retraining:
  when the file is missing it re-evaluates the checkpoint that ``metrics.json`` describes on the test
  split and writes it; either way it checks that the table reproduces ``metrics.json``
  (:func:`check_run_frames`), so the report never mixes two evaluations silently.

A table and ``metrics.json`` disagree when the run was scored by another version of the evaluation
(e.g. before the strict depth mask) or on data that has changed since; re-evaluating on another
device or thread count moves values by far less than the tolerance.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

from softennet.errors import DataError, UserError
from softennet.events import ProgressFn
from softennet.evaluation.frames_csv import (AGREEMENT_ATOL, AGREEMENT_RTOL, FRAMES_FILE, frames_file_name,
                                             read_frame_rows, write_frame_table)
from softennet.metric_registry import METRICS, frame_columns
from softennet.runfiles import read_json

REL_TOL, ABS_TOL = AGREEMENT_RTOL, AGREEMENT_ATOL


class FrameMetricsMismatchError(UserError):
    """A run's per-frame table does not reproduce its ``metrics.json``; the message names both and the metrics."""


class FrameMetricsMismatchWarning(UserWarning):
    """The same disagreement as :class:`FrameMetricsMismatchError`, reported without stopping."""


@dataclass
class RunEvaluation:
    """One evaluation of a run's checkpoint: the split's per-frame values and their summary."""

    run_dir: Path
    split: str
    checkpoint: str       # best | last
    dataset: Any          # the evaluated PairDataset
    frames: Any           # softennet.evaluation.metrics.FrameValues, one row per evaluated frame
    metrics: dict         # frames.summary() plus split, checkpoint, epochs_completed, global_step, camera_model
    subset: bool = False  # max_frames left frames of the split out

    def rows(self) -> list[dict]:
        """The per-frame table's rows (``sequence``, ``index``, the values)."""
        from softennet.evaluation.metrics import frame_table_rows

        return frame_table_rows(self.frames, self.dataset)


def evaluate_checkpoint(run_dir: Union[str, Path], split: str = "test", checkpoint: str = "best",
                 device: Optional[str] = None, max_frames: Optional[int] = None,
                 progress: Optional[ProgressFn] = None) -> RunEvaluation:
    """Evaluate ``run_dir/checkpoints/<checkpoint>.pt`` (best | last) on ``split`` (test | val) of the
    run's own data; ``device`` overrides the configured one, ``max_frames`` takes evenly spaced frames,
    ``progress`` receives the ``decode`` and ``eval`` events (:mod:`softennet.events`; None: nothing).
    Errors (a missing run, checkpoint or split, an empty split) name the file or the option."""
    # torch: loaded when a run is evaluated (the report imports this module and may never evaluate)
    from softennet.checkpoint import load_run
    from softennet.data.pairs import build_datasets
    from softennet.device import resolve_device
    from softennet.evaluation.metrics import evaluate_frames

    run = load_run(run_dir, checkpoint)
    dev = resolve_device(device or run.config.device)
    run.model.to(dev)
    datasets = build_datasets(run.config.data, seed=run.config.seed, progress=progress)
    if split not in datasets:
        raise UserError(f"--split: expected one of {', '.join(datasets)}, got {split!r}")
    dataset = datasets[split]
    if len(dataset) == 0:
        raise DataError(f"data: the {split} split of {run.config.data.dataset} has no frames")
    frames = evaluate_frames(run.model, dataset, run.config.eval, dev, max_frames=max_frames, progress=progress)
    metrics = frames.summary()
    metrics.update({"split": split, "checkpoint": checkpoint, "epochs_completed": run.meta.epochs_completed,
                    "global_step": run.meta.global_step, "camera_model": dataset.camera_model})
    return RunEvaluation(Path(run_dir), split, checkpoint, dataset, frames, metrics,
                         subset=len(frames) < len(dataset))


def write_run_frames(evaluation: RunEvaluation, path: Union[str, Path, None] = None) -> Path:
    """Write ``evaluation``'s per-frame table atomically to ``path`` (default: the run directory's
    :func:`~softennet.evaluation.frames_csv.frames_file_name` of its split and checkpoint) and return the path.
    A subset (``max_frames``) is never written to the default name: give ``path``."""
    if path is None:
        if evaluation.subset:
            raise UserError("the per-frame table of a --max-frames subset has no default file name; give one")
        path = evaluation.run_dir / frames_file_name(evaluation.split, evaluation.checkpoint)
    return write_frame_table(path, evaluation.rows())


# ---------------------------------------------------------------------------------------------
# a finished run's table and its metrics.json


def _summary_of_rows(rows: list[dict]) -> dict:
    """What evaluation reduces these per-frame rows to (the metrics.json keys of the values)."""
    from softennet.evaluation.metrics import FrameValues

    frames = FrameValues()
    columns = {name: [row.get(name) for row in rows] for name in frame_columns() if rows and name in rows[0]}
    frames.add(columns, range(len(rows)))
    return frames.summary()


def _close(a: Any, b: Any, rel_tol: float, abs_tol: float) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=rel_tol, abs_tol=abs_tol) or (math.isnan(a) and math.isnan(b))
    return a == b


def frame_metrics_mismatches(rows: list[dict], metrics: dict, rel_tol: float = REL_TOL,
                             abs_tol: float = ABS_TOL) -> list[str]:
    """How the metrics the per-frame ``rows`` reduce to differ from ``metrics`` (a ``metrics.json``):
    one line per registered metric that one side has and the other lacks or that differs beyond the
    tolerance, and per frame count (``n_frames``; ``n_depth_frames`` where both have it). Empty: they agree."""
    mine = _summary_of_rows(rows)
    names = [m for m in METRICS if m in mine or m in metrics] + ["n_frames"]
    names += ["n_depth_frames"] if "n_depth_frames" in mine and "n_depth_frames" in metrics else []
    out = []
    for name in names:
        a, b = mine.get(name), metrics.get(name)
        if a is None or b is None or not _close(a, b, rel_tol, abs_tol):
            out.append(f"{name}: {_text(a)} from the frames, {_text(b)} in metrics.json")
    return out


def _text(value: Any) -> str:
    return "none" if value is None else (f"{value:.6g}" if isinstance(value, float) else str(value))


def _report(mismatches: list[str], table: Path, metrics_file: Path, strict: bool) -> None:
    if not mismatches:
        return
    message = (f"{table} does not reproduce {metrics_file} (tolerance {REL_TOL:g} relative): "
               + "; ".join(mismatches) + ". The run was scored by another version of the evaluation or on "
               "other data; retrain it (a new run id) or evaluate it again with 'softennet eval'")
    if strict:
        raise FrameMetricsMismatchError(message)
    warnings.warn(FrameMetricsMismatchWarning(message), stacklevel=3)


def check_run_frames(run_dir: Union[str, Path], *, strict: bool = False) -> list[str]:
    """Check ``run_dir/metrics_frames.csv`` against ``run_dir/metrics.json``
    (:func:`frame_metrics_mismatches`); a disagreement is a :class:`FrameMetricsMismatchWarning`, or
    with ``strict`` a :class:`FrameMetricsMismatchError`. Returns the mismatches (empty where they
    agree, or where the run has no ``metrics.json`` yet); a missing table is a :class:`DataError`."""
    run_dir = Path(run_dir)
    metrics_file, table = run_dir / "metrics.json", run_dir / FRAMES_FILE
    metrics = read_json(metrics_file, "final test metrics")
    if metrics is None:
        return []
    mismatches = frame_metrics_mismatches(read_frame_rows(table), metrics)
    _report(mismatches, table, metrics_file, strict)
    return mismatches


def _final_checkpoint(run_dir: Path) -> str:
    """The checkpoint the trainer's test evaluation used: best.pt, or last.pt where there is no best.pt."""
    from softennet.checkpoint import checkpoint_path

    return "best" if checkpoint_path(run_dir, "best").is_file() else "last"


def ensure_frame_metrics(run_dir: Union[str, Path], *, device: Optional[str] = None, strict: bool = False,
                         progress: Optional[ProgressFn] = None) -> Path:
    """``run_dir/metrics_frames.csv`` of a finished run, evaluated now if missing (no training).

    A missing table is made by evaluating the checkpoint that ``metrics.json`` describes (``best.pt``,
    else ``last.pt``) on the run's test split, as the trainer's final evaluation does; ``device``
    overrides the run's, ``progress`` as :func:`evaluate_checkpoint`. Then the table, new or
    old, is checked against ``metrics.json`` (:func:`frame_metrics_mismatches`): a disagreement is a
    :class:`FrameMetricsMismatchWarning` (the table is kept: it is what the checkpoint scores now),
    or with ``strict`` a :class:`FrameMetricsMismatchError` (a new table is then not written).

    Raises :class:`DataError` for a run that has not finished (no ``metrics.json``), and the errors
    of :func:`evaluate_checkpoint` (missing configuration or checkpoint).
    """
    run_dir = Path(run_dir)
    metrics_file = run_dir / "metrics.json"
    metrics = read_json(metrics_file, "final test metrics")
    if metrics is None:
        raise DataError(f"{metrics_file}: missing; {run_dir} is not a finished run (train it first)")
    table = run_dir / FRAMES_FILE
    if table.is_file():
        check_run_frames(run_dir, strict=strict)
        return table
    evaluation = evaluate_checkpoint(run_dir, "test", _final_checkpoint(run_dir), device=device, progress=progress)
    rows = evaluation.rows()
    mismatches = frame_metrics_mismatches(rows, metrics)
    if strict:
        _report(mismatches, table, metrics_file, strict=True)
    write_frame_table(table, rows)
    _report(mismatches, table, metrics_file, strict=False)
    return table
