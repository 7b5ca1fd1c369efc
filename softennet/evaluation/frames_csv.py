"""A run's per-frame metrics file, ``metrics_frames.csv``: the one writer and its file names. No torch.

One row per evaluated frame, one header row. The columns, in this order: the frame's key
(:data:`~softennet.metric_registry.FRAME_KEYS`: ``sequence``, and ``index``, the frame index of the
frame's file name) and every per-frame value of
:data:`~softennet.metric_registry.FRAME_COLUMNS` (the seven Eigen depth metrics, ``scale``,
``photometric``, ``photometric_identity``, ``lumen_tp``, ``lumen_fp``, ``lumen_fn``, ``lumen_tn``).
An empty cell means the frame has no such value (no depth ground truth, a task the model does not
have). Floats are written in Python's shortest round-trip form, so the file holds the exact values
that the run's ``metrics.json`` averages; counts are whole numbers.

The report reads it with :func:`softennet.report.frame_metrics.read_frame_table`;
:func:`read_frame_rows` reads it back into the values the writer was given (the check that a
table and ``metrics.json`` agree).
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Iterable, Mapping, Optional, Union

from softennet.errors import DataError
from softennet.metric_registry import FRAME_KEYS, LUMEN_COUNTS, frame_columns
from softennet.runfiles import atomic_write_text

FRAMES_FILE = "metrics_frames.csv"  # the run's test split, of the checkpoint metrics.json describes
# how far a table value recomputed from the per-frame rows may land from metrics.json (relative, and
# absolute for values near 0): the trainer writes both from the same values (they agree to rounding);
# a re-evaluation on another device or thread count moves them by ~1e-6 relative, a change of
# protocol (or a stale table) by percent
AGREEMENT_RTOL = 1e-4
AGREEMENT_ATOL = 1e-6
TABLE_COLUMNS = (*FRAME_KEYS, *frame_columns())
Cell = Union[None, str, int, float]


def frames_file_name(split: str = "test", checkpoint: str = "best") -> str:
    """The per-frame file of one evaluation in a run directory: :data:`FRAMES_FILE` for the test split
    with ``best.pt`` (what the trainer writes beside ``metrics.json``), else
    ``metrics_frames_<split>.csv`` (``best.pt``) or ``metrics_frames_<split>_<checkpoint>.csv``, so
    no other evaluation ever replaces the run's own table."""
    if split == "test" and checkpoint == "best":
        return FRAMES_FILE
    suffix = split if checkpoint == "best" else f"{split}_{checkpoint}"
    return f"metrics_frames_{suffix}.csv"


def _cell(value: Cell, column: str, row: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise TypeError(f"frame table row {row + 1}, column {column!r}: expected a number or None, "
                        f"got {type(value).__name__}")
    return repr(value) if isinstance(value, float) else str(value)


def format_frame_table(rows: Iterable[Mapping[str, Cell]]) -> str:
    """The CSV text of ``rows`` (one mapping per frame: the key columns and any of the value columns;
    a value column a row lacks, or holds None or NaN, is an empty cell)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(TABLE_COLUMNS)
    for i, row in enumerate(rows):
        unknown = [k for k in row if k not in TABLE_COLUMNS]
        if unknown:
            raise ValueError(f"frame table row {i + 1}: unknown columns {unknown}; expected {', '.join(TABLE_COLUMNS)}")
        missing = [k for k in FRAME_KEYS if row.get(k) is None]
        if missing:
            raise ValueError(f"frame table row {i + 1}: no {' and '.join(missing)} (each frame needs "
                             f"{' and '.join(FRAME_KEYS)})")
        writer.writerow([_cell(row.get(name), name, i) for name in TABLE_COLUMNS])
    return out.getvalue()


def write_frame_table(path: Union[str, Path], rows: Iterable[Mapping[str, Cell]]) -> Path:
    """Write ``rows`` (see :func:`format_frame_table`) to ``path`` atomically; return the path."""
    return atomic_write_text(Path(path), format_frame_table(rows))


def _parse(cell: str, column: str, row: int, path: Path) -> Optional[Union[str, int, float]]:
    if column == FRAME_KEYS[0]:
        return cell
    if cell == "":
        return None
    try:
        return int(cell) if column in LUMEN_COUNTS or column == FRAME_KEYS[1] else float(cell)
    except ValueError:
        raise DataError(f"{path}: row {row + 1}, column {column!r}: {cell!r} is not a number") from None


def read_frame_rows(path: Union[str, Path]) -> list[dict]:
    """The rows of a file :func:`write_frame_table` wrote, as it was given them: ``sequence`` str,
    ``index`` and the counts int, the other values float, None for an empty cell. A file without
    the key columns, or with a cell that is not a number, is a :class:`DataError` naming it."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            if any(k not in header for k in FRAME_KEYS):
                raise DataError(f"{path}: not a per-frame metrics table (header {header}; "
                                f"expected {', '.join(FRAME_KEYS)} first)")
            return [{k: _parse(v or "", k, i, path) for k, v in record.items()} for i, record in enumerate(reader)]
    except OSError as exc:
        raise DataError(f"{path}: cannot read the per-frame metrics ({exc.strerror})") from None
