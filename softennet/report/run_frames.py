"""Each finished run's per-frame test metrics (``runs/<id>/metrics_frames.csv``), for the report's
statistics: which rows have them, and whether they agree with the run's ``metrics.json``.

A row gets confidence intervals, "indistinguishable from best" marks and claims only when every
finished seed of it has per-frame metrics; otherwise it keeps its mean ± std from ``metrics.json``
and the report says which runs lack the file. No torch.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Optional

from softennet.evaluation.frames_csv import AGREEMENT_ATOL, AGREEMENT_RTOL, FRAMES_FILE
from softennet.report.aggregate import MissingRunWarning, RunResult, Table
from softennet.report.frame_metrics import FrameTable, MetricStat, default_metric_stats, has_metric, read_frame_table
from softennet.report.verdicts import Runs, TableValues, frame_row_values
from softennet.evaluation.run_eval import ensure_frame_metrics



class MissingFramesWarning(MissingRunWarning):
    """A finished run has no per-frame metrics, or they disagree with its ``metrics.json``."""


def read_run_frames(run_dir: Path) -> Optional[FrameTable]:
    """The per-frame test metrics of a finished run; ``None`` when it has no ``metrics_frames.csv``
    and no checkpoint to make one from.

    The one place the report reads them. A finished run trained before the trainer wrote the table
    gets it here by re-evaluating its final checkpoint on the test split (no training; torch is
    imported only then).
    """
    run_dir = Path(run_dir)
    path = run_dir / FRAMES_FILE
    if not path.is_file() and (run_dir / "checkpoints").is_dir():
        print(f"{run_dir.name}: no {FRAMES_FILE}: re-evaluating its final checkpoint on the test split",
              file=sys.stderr)
        ensure_frame_metrics(run_dir)
    return read_frame_table(path) if path.is_file() else None


@dataclass
class TableFrames:
    """The per-frame metrics of one table's rows.

    ``runs``: label -> seed -> :class:`FrameTable` for the rows whose every finished seed has them;
    ``unavailable``: label -> why a row has none (no finished run, or the runs lacking the file);
    ``warnings``: one line per row with finished runs lacking the file, or per disagreeing run.
    """

    runs: dict[str, Runs] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def values(self, metrics: Iterable[str], where: str = "") -> TableValues:
        """The rows' per-seed table values of ``metrics`` (:func:`~softennet.report.verdicts.frame_row_values`:
        every run of the table must hold the same test frames), what the statistics are computed from."""
        return TableValues(frame_row_values(self.runs, metrics, where=where), dict(self.unavailable))


def _disagreement(run: RunResult, frames: FrameTable, stats: Mapping[str, MetricStat]) -> Optional[str]:
    """The first metric whose ``metrics.json`` value differs from the per-frame table value."""
    for name, stat in stats.items():
        value = (run.metrics or {}).get(name)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not has_metric(frames, stat):
            continue
        from_frames = stat.table_value(frames)
        if not math.isclose(value, from_frames, rel_tol=AGREEMENT_RTOL, abs_tol=AGREEMENT_ATOL):
            return f"{name} is {value!r} in metrics.json but {from_frames!r} from {FRAMES_FILE}"
    return None


def collect_table_frames(table: Table, run_dirs: Mapping[str, Path],
                         cache: Optional[dict[str, Optional[FrameTable]]] = None) -> TableFrames:
    """Read the per-frame metrics of every finished run of ``table`` (``run_dirs``: run id -> its
    directory; ``cache``: run id -> table, shared by the tables of one report so a run in several
    tables is read once)."""
    cache = {} if cache is None else cache
    stats = default_metric_stats()
    out = TableFrames()
    for row in table.rows:
        usable = [r for r in row.runs if r.usable]
        if not usable:
            out.unavailable[row.label] = f"row {row.label!r} has no finished run"
            continue
        tables, lacking = {}, []
        for run in usable:
            if run.id not in cache:
                cache[run.id] = read_run_frames(run_dirs[run.id])
            frames = cache[run.id]
            if frames is None:
                lacking.append(run)
                continue
            problem = _disagreement(run, frames, stats)
            if problem:
                out.warnings.append(f"{table.name}: {row.display}: seed {run.seed} (run {run.id}): {problem}; "
                                    "the claims use the per-frame values (re-evaluate the run to refresh both)")
            tables[run.seed] = frames
        if lacking:
            runs = ", ".join(f"seed {r.seed} (run {r.id})" for r in lacking)
            out.unavailable[row.label] = f"no {FRAMES_FILE} in {runs} of row {row.label!r}"
            out.warnings.append(f"{table.name}: {row.display}: no per-frame test metrics ({FRAMES_FILE}) in {runs}: "
                                "the row gets no confidence interval and the claims on it are not evaluated")
        else:
            out.runs[row.label] = tables
    return out
