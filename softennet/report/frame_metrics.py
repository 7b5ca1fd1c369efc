"""A run's per-frame test metrics and how its table value is computed from them. No torch.

A run's test set is a list of frames, each keyed by ``(sequence, index)``; a :class:`FrameTable`
holds one float column per metric (NaN where a frame has no value, e.g. no depth ground truth) and
the lumen confusion counts of each frame. What the report's table shows for the run (its *table
value*) is not always a mean over frames: IoU comes from the counts summed over the frames, since
IoU is not a mean of per-frame IoUs. Every rule here is therefore written as a **ratio of sums**
of per-frame additive terms: a run's value over any set of its frames comes from the totals of
those terms alone (the calibration simulator, :mod:`softennet.report.simulate`, builds such terms):

- :class:`MeanOfFrames` (depth, photometric): terms ``[x, 1]`` over the frames with a value,
  value ``sum x / count``;
- :class:`RatioOfSums` (one IoU): terms ``[sum of numerator counts, sum of denominator counts]``,
  value ``total numerator / total denominator`` (NaN when the denominator is 0: a class absent
  from both prediction and ground truth has no IoU);
- :class:`MeanOfParts` (mean IoU): the parts' terms side by side, value the mean of the parts'
  values over those that are defined (as :class:`softennet.evaluation.metrics.IoUAccumulator` does).

Which rule a metric has follows from its registry entry's ``reduce`` (``mean``: :class:`MeanOfFrames`,
``pooled_iou`` / ``pooled_mean_iou``: the IoU rules; a ``median`` has no additive form:
:class:`NotAdditive`), and its direction is the registry's; :func:`metric_stats` builds the table of
:class:`MetricStat` from registry metrics. A run's table value (:meth:`MetricStat.table_value`) is
the registry's own reduction (:func:`softennet.evaluation.reductions.split_value`, the one evaluation uses), so
the table shows what ``metrics.json`` holds; the additive terms let the simulator reduce many data sets
at once (:mod:`softennet.report.simulate`).
"""
from __future__ import annotations

import csv
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Optional, Protocol, Sequence

import numpy as np

from softennet.errors import UserError
from softennet.metric_registry import DIRECTIONS, FRAME_KEYS, LUMEN_COUNTS, METRICS, Metric
from softennet.evaluation.reductions import split_value

FrameKey = tuple[str, int]  # (sequence name, frame index)
KEY_COLUMNS = FRAME_KEYS  # (sequence name, frame index), as softennet.evaluation.frames_csv writes them


@dataclass(frozen=True, eq=False)
class FrameTable:
    """One run's per-frame test metrics.

    ``frames``: the F frame keys, in the run's order; ``columns``: metric or count name -> (F,)
    float64 array (NaN where the frame has no value); ``where``: what the table was read from
    (a file or a run), named in error messages.
    """

    frames: tuple[FrameKey, ...]
    columns: Mapping[str, np.ndarray]
    where: str = ""

    def __post_init__(self):
        twice = [] if len(set(self.frames)) == len(self.frames) else [
            key for key, n in Counter(self.frames).items() if n > 1]
        if twice:
            raise UserError(f"{self.label}: frame listed twice: {_frame_text(twice[0])}")
        n = len(self.frames)
        for name, values in self.columns.items():
            if np.shape(values) != (n,):
                raise UserError(f"{self.label}: column {name!r} has shape {np.shape(values)}, "
                                f"expected ({n},), one value per frame")

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def label(self) -> str:
        """How error messages name the table."""
        return self.where or "frame table"

    def column(self, name: str) -> np.ndarray:
        """The (F,) float64 column ``name``; a :class:`UserError` naming the table if absent."""
        if name not in self.columns:
            raise UserError(f"{self.label}: no column {name!r} "
                            f"(has: {', '.join(self.columns) or 'none'})")
        return np.asarray(self.columns[name], dtype=np.float64)

    @classmethod
    def from_records(cls, records: Iterable[Mapping], where: str = "") -> "FrameTable":
        """From one mapping per frame (e.g. :class:`csv.DictReader` rows): the key columns
        ``sequence`` and ``index`` plus numeric columns; an empty cell is NaN."""
        records = list(records)
        names = [k for k in (records[0] if records else {}) if k not in KEY_COLUMNS]
        frames, values = [], {name: np.empty(len(records)) for name in names}
        for i, record in enumerate(records):
            frames.append(_frame_key(record, i, where))
            for name in names:
                values[name][i] = _number(record.get(name), name, i, where)
        return cls(tuple(frames), values, where)


def read_frame_table(path) -> FrameTable:
    """Read a ``metrics_frames.csv`` (header row, one row per test frame) into a :class:`FrameTable`."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            return FrameTable.from_records(csv.DictReader(f), where=str(path))
    except OSError as exc:
        raise UserError(f"{path}: cannot read the per-frame metrics ({exc.strerror})") from exc


def _frame_key(record: Mapping, i: int, where: str) -> FrameKey:
    try:
        sequence, index = record[KEY_COLUMNS[0]], record[KEY_COLUMNS[1]]
    except KeyError as exc:
        raise UserError(f"{where or 'frame table'}: row {i + 1} has no {exc.args[0]!r} column "
                        f"(each frame needs {' and '.join(KEY_COLUMNS)})") from None
    try:
        return str(sequence), int(index)
    except (TypeError, ValueError):
        raise UserError(f"{where or 'frame table'}: row {i + 1}: index {index!r} is not an integer") from None


def _number(cell, name: str, i: int, where: str) -> float:
    if cell is None or (isinstance(cell, str) and cell.strip() == ""):
        return math.nan
    try:
        return float(cell)
    except (TypeError, ValueError):
        raise UserError(f"{where or 'frame table'}: row {i + 1}, column {name!r}: {cell!r} is not a number") from None


def _frame_text(key: FrameKey) -> str:
    return f"{key[0]}/{key[1]}"


# ---------------------------------------------------------------------------------------------
# aggregation rules: per-frame additive terms (F, k) and the value of their totals (..., k)


class Aggregation(Protocol):
    """How a run's table value comes from its frames, as a function of per-frame additive terms."""

    @property
    def n_terms(self) -> int:
        """k, the number of additive terms per frame."""

    @property
    def columns(self) -> tuple[str, ...]:
        """The frame-table columns the terms are read from."""

    def terms(self, table: FrameTable) -> np.ndarray:
        """(F, k) per-frame terms, finite; their sum over any multiset of frames gives the totals."""

    def value(self, totals: np.ndarray) -> np.ndarray:
        """(..., k) totals -> (...) metric values, NaN where undefined."""


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """numerator / denominator, NaN where the denominator is 0 (no warning)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denominator > 0, numerator / np.where(denominator > 0, denominator, 1.0), np.nan)


@dataclass(frozen=True)
class MeanOfFrames:
    """Mean of one column over the frames that have a value (finite); NaN frames are left out."""

    column: str

    @property
    def columns(self) -> tuple[str, ...]:
        return (self.column,)

    @property
    def n_terms(self) -> int:
        return 2

    def terms(self, table: FrameTable) -> np.ndarray:
        """(F, 2): ``[x, 1]`` for frames with a finite value, ``[0, 0]`` for the others."""
        x = table.column(self.column)
        if not np.isfinite(x).any():
            raise UserError(f"{table.label}: column {self.column!r} has no value in any frame")
        has = np.isfinite(x)
        return np.stack([np.where(has, x, 0.0), has.astype(np.float64)], axis=-1)

    def value(self, totals: np.ndarray) -> np.ndarray:
        """(..., 2) totals -> (...) mean."""
        return _ratio(totals[..., 0], totals[..., 1])


@dataclass(frozen=True)
class RatioOfSums:
    """Total of the ``numerator`` count columns over the total of the ``denominator`` ones."""

    numerator: tuple[str, ...]
    denominator: tuple[str, ...]

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.numerator + self.denominator))

    @property
    def n_terms(self) -> int:
        return 2

    def terms(self, table: FrameTable) -> np.ndarray:
        """(F, 2): per frame, the numerator's and the denominator's counts."""
        counts = {name: _counts(table, name) for name in {*self.numerator, *self.denominator}}
        return np.stack([sum(counts[n] for n in self.numerator), sum(counts[n] for n in self.denominator)], axis=-1)

    def value(self, totals: np.ndarray) -> np.ndarray:
        return _ratio(totals[..., 0], totals[..., 1])


def _counts(table: FrameTable, name: str) -> np.ndarray:
    values = table.column(name)
    bad = ~np.isfinite(values) | (values < 0) | (values != np.round(values))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise UserError(f"{table.label}: column {name!r}, frame {_frame_text(table.frames[i])}: "
                        f"{float(values[i])!r} is not a pixel count (a whole number >= 0)")
    return values


@dataclass(frozen=True)
class MeanOfParts:
    """Mean of several rules' values, over the parts defined (not NaN) in each total."""

    parts: tuple[Aggregation, ...]

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(name for part in self.parts for name in part.columns))

    @property
    def n_terms(self) -> int:
        return sum(p.n_terms for p in self.parts)

    def terms(self, table: FrameTable) -> np.ndarray:
        return np.concatenate([p.terms(table) for p in self.parts], axis=-1)

    def value(self, totals: np.ndarray) -> np.ndarray:
        values, start = [], 0
        for part in self.parts:
            values.append(part.value(totals[..., start:start + part.n_terms]))
            start += part.n_terms
        stacked = np.stack(values, axis=-1)
        defined = np.isfinite(stacked)
        count = defined.sum(axis=-1)
        return _ratio(np.where(defined, stacked, 0.0).sum(axis=-1), count.astype(np.float64))


_TP, _FP, _FN, _TN = LUMEN_COUNTS
LUMEN_IOU = RatioOfSums((_TP,), (_TP, _FP, _FN))
# the wall (background) class: its true positives are the lumen's true negatives, and the lumen's
# false negatives / positives are its false positives / negatives
WALL_IOU = RatioOfSums((_TN,), (_TN, _FP, _FN))
MEAN_IOU = MeanOfParts((LUMEN_IOU, WALL_IOU))
# the additive rules of the registry's pooled reductions (Metric.reduce)
POOLED_RULES = {"pooled_iou": LUMEN_IOU, "pooled_mean_iou": MEAN_IOU}


@dataclass(frozen=True)
class NotAdditive(MeanOfFrames):
    """The rule of a metric whose split value is no ratio of sums (``reduce: median``, ...): its
    terms are :class:`MeanOfFrames`' ``[x, 1]``, but no value comes from their totals, so a
    statistic of totals refuses it (naming the metric) instead of treating it as a mean. The
    verdicts, which need one value per run, take the run's table value instead
    (:func:`softennet.report.verdicts.run_values`)."""

    metric: str = ""
    reduce: str = ""

    def value(self, totals: np.ndarray) -> np.ndarray:
        raise UserError(f"metric {self.metric!r} is reduced by {self.reduce} over frames, which is not a ratio "
                        "of sums: its value cannot come from per-frame totals (a run's value is its table "
                        "value, MetricStat.table_value)")


# ---------------------------------------------------------------------------------------------
# the metric table: name -> rule and direction


@dataclass(frozen=True)
class MetricStat:
    """What the statistics need to know of a metric: its rule and whether lower (``"min"``) or
    higher (``"max"``) is better; ``metric`` is its registry entry."""

    name: str
    direction: str
    aggregation: Aggregation  # MeanOfFrames | RatioOfSums | MeanOfParts | NotAdditive
    metric: Optional[Metric] = None  # None: METRICS[name]

    def table_value(self, table: FrameTable) -> float:
        """The run's value as its table shows it: the registry's reduction of its frames
        (:func:`softennet.evaluation.reductions.split_value`, as evaluation computes it); NaN where undefined.
        A missing column, a column with no value or a count that is not a pixel count is a
        :class:`UserError` naming the table (the checks of the rule's terms)."""
        self.aggregation.terms(table)
        value = split_value(self.metric or METRICS[self.name], table.columns)
        return math.nan if value is None else float(value)


def has_metric(table: FrameTable, stat: MetricStat) -> bool:
    """Whether the run has the columns ``stat`` is computed from, with some value (a task that is
    off, e.g. depth in the lumen baseline, gives no column)."""
    return all(name in table.columns and np.isfinite(table.column(name)).any()
               for name in stat.aggregation.columns)


def aggregation_for(metric: Metric) -> Aggregation:
    """The additive rule of a registry metric, by its ``reduce``: ``mean`` a :class:`MeanOfFrames` of
    its column, the pooled IoUs their :data:`POOLED_RULES`, any other :class:`NotAdditive`."""
    if metric.reduce == "mean":
        return MeanOfFrames(metric.of[0])
    if metric.reduce in POOLED_RULES:
        return POOLED_RULES[metric.reduce]
    return NotAdditive(metric.of[0], metric.name, metric.reduce)


def metric_stats(metrics: Iterable[Metric]) -> dict[str, MetricStat]:
    """name -> :class:`MetricStat` of registry metrics (:class:`~softennet.metric_registry.Metric`).
    Metrics with no direction (diagnostics such as the scaling ratio) are left out: they are never
    compared."""
    out = {}
    for metric in metrics:
        if metric.direction is None:
            continue
        if metric.direction not in DIRECTIONS:
            raise UserError(f"metric {metric.name!r}: direction {metric.direction!r}; expected min or max")
        out[metric.name] = MetricStat(metric.name, metric.direction, aggregation_for(metric), metric)
    return out


def default_metric_stats() -> dict[str, MetricStat]:
    """The registry's metrics (:data:`softennet.metric_registry.METRICS`) as a metric table."""
    return metric_stats(METRICS.values())


def get_stat(stats: Optional[Mapping[str, MetricStat]], metric: str, where: str) -> MetricStat:
    stats = default_metric_stats() if stats is None else stats
    if metric not in stats:
        raise UserError(f"{where}: metric {metric!r} cannot be compared; expected one of {', '.join(stats)}")
    return stats[metric]


def stack_terms(tables: Sequence[FrameTable], aggregation, wheres: Sequence[str]) -> np.ndarray:
    """(len(tables), F, k) terms of every table, with the frames in the first table's order.

    All tables must hold the same test frames; ``wheres`` names each table (e.g. ``"row softennet,
    seed 1"``) in the error that says which frames differ.
    """
    first = tables[0]
    if first.n_frames == 0:
        raise UserError(f"{wheres[0]} ({first.label}): no test frames")
    order = None
    out = np.empty((len(tables), first.n_frames, aggregation.n_terms))
    for j, (table, where) in enumerate(zip(tables, wheres)):
        if table.frames == first.frames:  # the usual case: the same frames in the same order
            out[j] = aggregation.terms(table)
            continue
        order = order or {key: i for i, key in enumerate(first.frames)}
        if set(table.frames) != set(order):
            missing = [k for k in first.frames if k not in set(table.frames)]
            extra = [k for k in table.frames if k not in order]
            example = _frame_text((missing or extra)[0])
            raise UserError(f"{where} ({table.label}): its test frames differ from "
                            f"{wheres[0]}'s: {len(missing)} missing, {len(extra)} extra (e.g. {example}); "
                            "rows are compared on the same frames")
        position = np.array([order[k] for k in table.frames])
        out[j, position] = aggregation.terms(table)
    return out
