"""Statistics behind the result tables: each row's spread over seeds and which rows cannot be told
from the best, both at the seed level (the training runs are the replicates). No torch.

Both work on a row's per-seed table values (:class:`softennet.report.verdicts.RowValues`), however
they were obtained (:func:`row_spread`, :func:`rank_column` and :func:`table_statistics` compute them
from per-frame metrics first):

- :func:`spread_of`: a row's mean over seeds of the table value, the sample std (n - 1) and n,
  and, where n > 1, the 95% Student t interval of that mean (n - 1 df; ``scipy.stats.t``). With
  one seed there is no interval: frames alone say nothing about how another training run would land.
- :func:`rank_rows`: the best row of a metric column (best mean over seeds, by the metric's
  direction; the first in order on a tie) and the rows whose per-seed paired difference with it
  (:func:`softennet.report.verdicts.seed_differences`, over the seeds they share) has a 95% t
  interval that contains 0 (or none: one shared seed): "cannot be told from the best". These are
  per-column marks, not claims: no correction over the rows (one would only widen the intervals
  and mark more rows).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from softennet.errors import UserError
from softennet.report.aggregate import sample_std
from softennet.report.frame_metrics import MetricStat, get_stat
from softennet.report.seed_stats import paired_t
from softennet.report.verdicts import (LEVEL, RowValues, Runs, SeedValues, ci_contains_zero, frame_row_values,
                                       seed_differences)


@dataclass(frozen=True)
class RowSpread:
    """One row's cell of one metric column: mean ± std (n) over seeds, CI where n > 1."""

    label: str
    metric: str
    mean: float
    std: Optional[float]  # sample std over seeds (n - 1); None for one seed
    n: int
    ci: Optional[tuple[float, float]]  # 95% t interval of the mean over seeds; None for one seed
    seeds: tuple[int, ...]


@dataclass(frozen=True)
class ColumnRanking:
    """A metric column's best row and the rows the seed-level t interval cannot tell from it."""

    metric: str
    direction: str
    best: str
    indistinguishable: tuple[str, ...]  # other rows whose paired difference's t interval contains 0
    untested: tuple[str, ...]  # rows sharing no seed with the best: not compared


def spread_of(label: str, metric: str, values: SeedValues) -> RowSpread:
    """Mean, std, n and (n > 1) the t interval over seeds of row ``label``'s per-seed values of ``metric``."""
    seeds = sorted(values)
    numbers = [float(values[s]) for s in seeds]
    ci = paired_t(np.asarray(numbers), LEVEL).ci if len(seeds) > 1 else None
    return RowSpread(label, metric, float(np.mean(numbers)), sample_std(numbers), len(seeds), ci, tuple(seeds))


def rank_rows(rows: Mapping[str, SeedValues], metric: str, direction: str, *,
              means: Optional[Mapping[str, float]] = None) -> Optional[ColumnRanking]:
    """The best row of ``metric`` among ``rows`` (label -> seed -> table value) by ``direction``
    (``"min"``: lower is better) and the rows indistinguishable from it; ``None`` with fewer than two
    rows. ``means``: the rows' means over seeds when already computed (else from the values)."""
    if len(rows) < 2:
        return None
    if means is None:
        means = {label: float(np.mean(list(values.values()))) for label, values in rows.items()}
    sign = 1.0 if direction == "min" else -1.0
    best = min(rows, key=lambda label: sign * means[label])  # min() keeps the first on a tie
    same, untested = [], []
    for label in rows:
        if label == best:
            continue
        if not set(rows[label]) & set(rows[best]):
            untested.append(label)
            continue
        diff = seed_differences(rows[best], rows[label], where=f"column {metric}: rows {best} and {label}")
        if ci_contains_zero(paired_t(diff.values, LEVEL).ci):
            same.append(label)
    return ColumnRanking(metric, direction, best, tuple(same), tuple(untested))


def _metric_values(rows: Mapping[str, RowValues], metric: str) -> dict[str, SeedValues]:
    """label -> seed -> value of the rows that have ``metric``."""
    return {label: row.metrics[metric] for label, row in rows.items() if metric in row.metrics}


def row_spread(label: str, runs: Runs, stat: MetricStat) -> RowSpread:
    """:func:`spread_of` row ``label``'s table value of ``stat``, from its runs' per-frame metrics."""
    rows = frame_row_values({label: runs}, [stat.name], {stat.name: stat})
    if stat.name not in rows[label].metrics:
        raise UserError(f"row {label}: no {stat.name} in the per-frame metrics of its runs")
    return spread_of(label, stat.name, rows[label].metrics[stat.name])


def rank_column(runs: Mapping[str, Runs], stat: MetricStat, *, means: Optional[Mapping[str, float]] = None) -> Optional[ColumnRanking]:
    """:func:`rank_rows` on ``runs`` (label -> seed -> per-frame metrics, rows that have the metric)."""
    rows = frame_row_values(runs, [stat.name], {stat.name: stat})
    lacking = [label for label, row in rows.items() if stat.name not in row.metrics]
    if lacking:
        raise UserError(f"column {stat.name}: rows {lacking} have no {stat.name} in their per-frame metrics")
    return rank_rows(_metric_values(rows, stat.name), stat.name, stat.direction, means=means)


def value_statistics(rows: Mapping[str, RowValues], metrics: Sequence[str],
                     stats: Optional[Mapping[str, MetricStat]] = None) -> tuple[dict[tuple[str, str], RowSpread], dict[str, ColumnRanking]]:
    """For a table of rows ``rows`` (label -> :class:`RowValues`) and metric columns ``metrics``:
    ``{(label, metric): RowSpread}`` for every row that has the metric, and ``{metric: ColumnRanking}``
    for every column with two rows or more."""
    spreads, rankings = {}, {}
    for metric in metrics:
        stat = get_stat(stats, metric, f"table column {metric!r}")
        with_metric = _metric_values(rows, metric)
        for label, values in with_metric.items():
            spreads[label, metric] = spread_of(label, metric, values)
        ranking = rank_rows(with_metric, metric, stat.direction,
                            means={label: spreads[label, metric].mean for label in with_metric})
        if ranking is not None:
            rankings[metric] = ranking
    return spreads, rankings


def table_statistics(runs: Mapping[str, Runs], metrics: Sequence[str],
                     stats: Optional[Mapping[str, MetricStat]] = None) -> tuple[dict[tuple[str, str], RowSpread], dict[str, ColumnRanking]]:
    """:func:`value_statistics` of the rows ``runs`` (label -> seed -> per-frame metrics)."""
    return value_statistics(frame_row_values(runs, metrics, stats), metrics, stats)
