"""Statistics behind the result tables: each row's spread over seeds and which rows cannot be told
from the best, both at the seed level (the training runs are the replicates). No torch.

- :func:`row_spread`: a row's mean over seeds of the table value, the sample std (n - 1) and n,
  and, where n > 1, the 95% Student t interval of that mean (n - 1 df; ``scipy.stats.t``). With
  one seed there is no interval: frames alone say nothing about how another training run would land.
- :func:`rank_column`: the best row of a metric column (best mean over seeds, by the metric's
  direction; the first in order on a tie) and the rows whose per-seed paired difference with it
  (:func:`softennet.report.verdicts.per_seed_differences`, over the seeds they share) has a 95% t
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
from softennet.report.frame_metrics import FrameTable, MetricStat, get_stat, stack_terms
from softennet.report.seed_stats import paired_t
from softennet.report.verdicts import LEVEL, Runs, ci_contains_zero, defined_seed_values, per_seed_differences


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


def has_metric(table: FrameTable, stat: MetricStat) -> bool:
    """Whether the run has the columns ``stat`` is computed from, with some value (a task that is
    off, e.g. depth in the lumen baseline, gives no column)."""
    return all(name in table.columns and np.isfinite(table.column(name)).any()
               for name in stat.aggregation.columns)


def _row_has_metric(label: str, runs: Runs, stat: MetricStat) -> bool:
    """Whether every run of the row has the metric; an error when only some seeds do."""
    present = {s: has_metric(t, stat) for s, t in runs.items()}
    if any(present.values()) and not all(present.values()):
        lacking = [s for s, ok in present.items() if not ok]
        raise UserError(f"row {label}: seeds {lacking} have no {stat.name} in their per-frame metrics, "
                        f"seeds {[s for s, ok in present.items() if ok]} do")
    return bool(present) and all(present.values())


def row_spread(label: str, runs: Runs, stat: MetricStat) -> RowSpread:
    """Mean, std, n and (n > 1) the t interval of row ``label``'s table value of ``stat`` over seeds."""
    seeds = sorted(runs)
    names = [f"row {label}, seed {s}" for s in seeds]
    terms = stack_terms([runs[s] for s in seeds], stat.aggregation, names)[None]  # (1, S, F, k)
    values = [float(v) for v in defined_seed_values(terms, stat, names)[0]]
    ci = paired_t(np.asarray(values), LEVEL).ci if len(seeds) > 1 else None
    return RowSpread(label, stat.name, float(np.mean(values)), sample_std(values), len(seeds), ci, tuple(seeds))


def rank_column(runs: Mapping[str, Runs], stat: MetricStat, *, means: Optional[Mapping[str, float]] = None) -> Optional[ColumnRanking]:
    """The best row of ``stat`` among ``runs`` (label -> seed -> table, rows that have the metric)
    and the rows indistinguishable from it; ``None`` with fewer than two rows. ``means``: the rows'
    means over seeds when already computed (else recomputed)."""
    if len(runs) < 2:
        return None
    if means is None:
        means = {label: float(np.mean([stat.table_value(t) for t in tables.values()]))
                 for label, tables in runs.items()}
    sign = 1.0 if stat.direction == "min" else -1.0
    best = min(runs, key=lambda label: sign * means[label])  # min() keeps the first on a tie
    same, untested = [], []
    for label in runs:
        if label == best:
            continue
        if not set(runs[label]) & set(runs[best]):
            untested.append(label)
            continue
        diff = per_seed_differences(runs[best], runs[label], stat, where=f"column {stat.name}", labels=(best, label))
        if ci_contains_zero(paired_t(diff.values, LEVEL).ci):
            same.append(label)
    return ColumnRanking(stat.name, stat.direction, best, tuple(same), tuple(untested))


def table_statistics(runs: Mapping[str, Runs], metrics: Sequence[str],
                     stats: Optional[Mapping[str, MetricStat]] = None) -> tuple[dict[tuple[str, str], RowSpread], dict[str, ColumnRanking]]:
    """For a table of rows ``runs`` (label -> seed -> table) and metric columns ``metrics``:
    ``{(label, metric): RowSpread}`` for every row whose runs have the metric, and
    ``{metric: ColumnRanking}`` for every column with two rows or more."""
    spreads, rankings = {}, {}
    for metric in metrics:
        stat = get_stat(stats, metric, f"table column {metric!r}")
        with_metric = {label: tables for label, tables in runs.items() if _row_has_metric(label, tables, stat)}
        for label, tables in with_metric.items():
            spreads[label, metric] = row_spread(label, tables, stat)
        ranking = rank_column(with_metric, stat, means={label: spreads[label, metric].mean for label in with_metric})
        if ranking is not None:
            rankings[metric] = ranking
    return spreads, rankings
