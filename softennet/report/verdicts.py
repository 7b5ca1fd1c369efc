"""Verdicts on declared comparisons from the per-seed paired differences. No torch.

A comparison says "row ``better`` beats row ``than`` on ``metric``". Everything here works on the
rows' per-seed **table values** (:class:`RowValues`: one number per run, each over all the run's test
frames, an IoU from the summed confusion counts): the training runs are the replicates. They come
from the runs' per-frame metrics (:func:`frame_row_values`, the run store's path) or from the values a
report recorded (:mod:`softennet.report.rejudge`); either way the same functions judge them. Over
the seeds both rows share (paired by seed), :func:`seed_differences` gives ``d_s`` = better's table
value minus than's, one per seed s. :func:`judge_comparisons` then, for a report's comparisons
(:func:`evaluate_comparisons`: the same from per-frame metrics):

- every comparison: ``diff`` = mean of ``d_s``, its Student t interval (S - 1 df) and the paired t
  test's two-sided ``p`` (:func:`softennet.report.seed_stats.paired_t`), ``sd`` of the ``d_s`` and,
  with a margin, the TOST p (:func:`~softennet.report.seed_stats.tost_p`);
- the **primary** comparisons (one metric per claim) form one family:
  :func:`~softennet.report.seed_stats.judge_family_detail` at level ``alpha`` gives ``p_holm`` and
  the verdict (supported, contradicted, equivalent, inconclusive; too few seeds below
  :data:`~softennet.report.seed_stats.MIN_SEEDS`); every inconclusive one gets ``seeds_needed``;
- the **secondary** ones (the claim's other metrics) keep their uncorrected interval and p, no verdict.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

from softennet.errors import UserError
from softennet.report.frame_metrics import (FrameTable, MetricStat, NotAdditive, default_metric_stats, get_stat,
                                            has_metric, stack_terms)
from softennet.report.seed_stats import MIN_SEEDS, judge_family_detail, paired_t, seeds_needed, tost_p

ALPHA = 0.05
LEVEL = 0.95
POWER = 0.8
VERDICTS = ("supported", "contradicted", "equivalent", "inconclusive", "too few seeds")
METHOD = "seed-level paired t"  # report.json statistics.method; the README check reads it

Runs = Mapping[int, FrameTable]  # seed -> that run's per-frame metrics
SeedValues = Mapping[int, float]  # seed -> that run's table value of one metric


@dataclass(frozen=True)
class RowValues:
    """One row's per-seed table values, what its intervals, marks and verdicts are computed from.

    ``metrics``: metric -> seed -> the run's table value, for the metrics every finished seed of
    the row has; ``n_frames``: the test frames each value is over (``None``: not recorded)."""

    metrics: Mapping[str, SeedValues]
    n_frames: Optional[int] = None


@dataclass
class TableValues:
    """The per-seed table values of one table: ``rows`` label -> :class:`RowValues`, for the rows
    whose every finished seed has values; ``unavailable`` label -> why a row has none."""

    rows: dict[str, RowValues] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Comparison:
    """One declared comparison: ``better`` beats ``than`` on ``metric`` (row labels); ``primary``:
    the claim's primary metric (judged, Holm-corrected), else secondary (interval only);
    ``margin``: the smallest difference that matters (primary only; ``None``: no equivalence test)."""

    name: str
    metric: str
    better: str
    than: str
    primary: bool = True
    margin: Optional[float] = None


@dataclass(frozen=True)
class SeedDifferences:
    """The per-seed paired differences of one comparison."""

    seeds: tuple[int, ...]
    values: np.ndarray  # (S,) better's table value minus than's, per shared seed
    n_frames: Optional[int]  # the test frames of each value (None: not recorded)


@dataclass(frozen=True)
class ClaimResult:
    """The record a report lists for one comparison (NaN-free: undefined numbers are ``None``)."""

    name: str
    metric: str
    primary: bool
    better: str
    than: str
    direction: str
    diff: float
    ci: tuple[Optional[float], Optional[float]]
    p: Optional[float]  # paired t test, two-sided, uncorrected
    p_holm: Optional[float]  # primary: adjusted p in the family's step-down; None for secondary
    margin: Optional[float]
    p_tost: Optional[float]  # two one-sided t tests against the margin, uncorrected
    verdict: Optional[str]  # primary only
    n_seeds: int
    seeds: tuple[int, ...]
    per_seed: tuple[float, ...]  # the d_s, in ``seeds`` order
    seeds_needed: Optional[int]  # inconclusive primaries: paired seeds for 80% power (None: > 50)
    sd: Optional[float]  # sample sd of the d_s
    sd_pooled: Optional[float]  # the sd seeds_needed uses: pooled over the report's comparisons of the metric
    level: Optional[float]  # primary: the nominal level its tests face in the family's step-down
    p_tost_holm: Optional[float]
    n_frames: Optional[int]

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (tuples as lists)."""
        out = asdict(self)
        out["ci"], out["seeds"], out["per_seed"] = list(self.ci), list(self.seeds), list(self.per_seed)
        return out


def _finite(value) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def shared_seeds(better: Runs, other: Runs, where: str) -> list[int]:
    """The seeds both rows have, sorted; a :class:`UserError` naming ``where`` when there is none."""
    seeds = sorted(set(better) & set(other))
    if not seeds:
        raise UserError(f"{where}: the two rows share no seed (seeds {sorted(better)} and {sorted(other)}); "
                        "a paired comparison needs runs of the same seed in both")
    return seeds


def seed_values(terms: np.ndarray, aggregation) -> np.ndarray:
    """(rows, S, F, k) per-frame terms -> (rows, S) table values (each run over all its frames)."""
    return aggregation.value(terms.sum(axis=-2))


def run_values(tables: Sequence[FrameTable], stat: MetricStat, names: Sequence[str]) -> np.ndarray:
    """(len(tables),) table values of ``stat`` of runs that all hold the same test frames (checked:
    :func:`~softennet.report.frame_metrics.stack_terms`). An additive rule's value comes from the
    run's summed per-frame terms; a reduction with no additive form (a median:
    :class:`~softennet.report.frame_metrics.NotAdditive`) is the registry's reduction of the run's
    frames (:meth:`MetricStat.table_value`), as evaluation computes it. A :class:`UserError` names
    the run (``names``, one per table) whose value is undefined (e.g. an IoU of a class absent from
    every frame)."""
    terms = stack_terms(tables, stat.aggregation, names)
    if isinstance(stat.aggregation, NotAdditive):
        values = np.array([stat.table_value(table) for table in tables], dtype=np.float64)
    else:
        values = seed_values(terms, stat.aggregation)
    undefined = np.flatnonzero(~np.isfinite(values))
    if undefined.size:
        raise UserError(f"{names[undefined[0]]}: {stat.name} is undefined over its test frames")
    return values


def row_has_metric(label: str, present: Mapping[int, bool], metric: str, source: str = "per-frame metrics") -> bool:
    """Whether every seed of row ``label`` has ``metric`` (``present``: seed -> whether its run has
    it in its ``source``); a :class:`UserError` when only some do."""
    if any(present.values()) and not all(present.values()):
        lacking = [s for s, ok in present.items() if not ok]
        raise UserError(f"row {label}: seeds {lacking} have no {metric} in their {source}, "
                        f"seeds {[s for s, ok in present.items() if ok]} do")
    return bool(present) and all(present.values())


def frame_row_values(runs: Mapping[str, Runs], metrics: Iterable[str], stats: Optional[Mapping[str, MetricStat]] = None,
                     *, where: str = "") -> dict[str, RowValues]:
    """Each row's per-seed table values of ``metrics`` from its runs' per-frame metrics (``runs``:
    label -> seed -> :class:`FrameTable`, the rows of one table). A metric without a direction
    (never compared) is left out, and so is one a row's runs lack (an error when only some seeds
    have it). Every run must hold the same test frames: the error names the first that does not,
    as ``<where>: row <label>, seed <s>``."""
    stats = default_metric_stats() if stats is None else stats
    prefix = f"{where}: " if where else ""
    keys = [(label, seed) for label, tables in runs.items() for seed in sorted(tables)]
    names = {key: f"{prefix}row {key[0]}, seed {key[1]}" for key in keys}
    for label, seed in keys:
        if runs[label][seed].n_frames == 0:
            raise UserError(f"{names[label, seed]} ({runs[label][seed].label}): no test frames")
    values: dict[str, dict[str, dict[int, float]]] = {label: {} for label in runs}
    for metric in dict.fromkeys(m for m in metrics if m in stats):
        stat = stats[metric]
        rows = {label for label, tables in runs.items()
                if row_has_metric(label, {s: has_metric(t, stat) for s, t in tables.items()}, metric)}
        having = [key for key in keys if key[0] in rows]
        if not having:
            continue
        wheres = [names[key] for key in having]
        for (label, seed), value in zip(having, run_values([runs[label][seed] for label, seed in having], stat, wheres)):
            values[label].setdefault(metric, {})[seed] = float(value)
    return {label: RowValues(values[label], next(iter(tables.values())).n_frames if tables else None)
            for label, tables in runs.items()}


def seed_differences(better: SeedValues, other: SeedValues, *, where: str = "comparison",
                     n_frames: Optional[int] = None) -> SeedDifferences:
    """``d_s`` = better's table value minus other's, for each seed both rows have (sorted)."""
    seeds = shared_seeds(better, other, where)
    return SeedDifferences(tuple(seeds), np.array([better[s] - other[s] for s in seeds], dtype=np.float64), n_frames)


def row_differences(rows: Mapping[str, RowValues], better: str, than: str, metric: str,
                    where: str = "comparison") -> SeedDifferences:
    """:func:`seed_differences` of rows ``better`` and ``than`` of ``rows`` on ``metric``; a
    :class:`UserError` naming ``where`` when a row has no values of it."""
    for label in (better, than):
        if metric not in rows[label].metrics:
            raise UserError(f"{where}: row {label!r} has no {metric} values "
                            f"(it has: {', '.join(rows[label].metrics) or 'none'})")
    frames = {rows[better].n_frames, rows[than].n_frames}
    return seed_differences(rows[better].metrics[metric], rows[than].metrics[metric], where=where,
                            n_frames=frames.pop() if len(frames) == 1 else None)


def per_seed_differences(better: Runs, other: Runs, stat: MetricStat, *, where: str = "comparison",
                         labels: tuple[str, str] = ("better", "than")) -> SeedDifferences:
    """``d_s`` = better's table value of ``stat`` minus other's, for each seed both rows have, from
    their per-frame metrics (:func:`frame_row_values`, then :func:`row_differences`)."""
    rows = frame_row_values({labels[0]: better, labels[1]: other}, [stat.name], {stat.name: stat}, where=where)
    return row_differences(rows, labels[0], labels[1], stat.name, where)


def pooled_sd(differences: Sequence[np.ndarray]) -> Optional[float]:
    """sqrt(sum (n_i - 1) s_i^2 / sum (n_i - 1)) over the arrays with two values or more; None if none."""
    df = sum(d.size - 1 for d in differences if d.size > 1)
    if df == 0:
        return None
    return math.sqrt(sum(float(np.sum((d - d.mean()) ** 2)) for d in differences if d.size > 1) / df)


def _resolve(comparisons: Sequence[Comparison], rows: Mapping[str, RowValues], stats) -> list:
    """(comparison, stat, SeedDifferences) of each comparison, with the errors naming the claim."""
    out = []
    for c in comparisons:
        where = f"claim {c.name!r} ({c.better} vs {c.than}, {c.metric})"
        for label in (c.better, c.than):
            if label not in rows:
                raise UserError(f"{where}: no runs of row {label!r} (rows: {', '.join(rows)})")
        stat = get_stat(stats, c.metric, where)
        out.append((c, stat, row_differences(rows, c.better, c.than, c.metric, where)))
    return out


def evaluate_comparisons(comparisons: Sequence[Comparison], runs: Mapping[str, Runs],
                         stats: Optional[Mapping[str, MetricStat]] = None, *, alpha: float = ALPHA) -> list[ClaimResult]:
    """:func:`judge_comparisons` on the per-seed table values of ``runs`` (row label -> seed ->
    :class:`FrameTable`, the rows of one table: every run holds the same test frames)."""
    return judge_comparisons(comparisons, frame_row_values(runs, [c.metric for c in comparisons], stats), stats,
                             alpha=alpha)


def judge_comparisons(comparisons: Sequence[Comparison], rows: Mapping[str, RowValues],
                      stats: Optional[Mapping[str, MetricStat]] = None, *, alpha: float = ALPHA) -> list[ClaimResult]:
    """Every comparison of a report, in the order given; the primary ones judged as one family at
    family-wise level ``alpha`` (a sequential procedure passes the level it spends on this look).

    ``rows``: row label -> :class:`RowValues`; ``stats``: metric name -> :class:`MetricStat`, for
    the directions (default: :func:`~softennet.report.frame_metrics.default_metric_stats`).
    """
    resolved = _resolve(comparisons, rows, stats)
    primary = [i for i, (c, _, _) in enumerate(resolved) if c.primary]
    judged = dict(zip(primary, judge_family_detail(
        [resolved[i][2].values for i in primary], [resolved[i][1].direction for i in primary],
        [resolved[i][0].margin for i in primary], alpha=alpha, min_seeds=MIN_SEEDS)))
    pooled = {metric: pooled_sd([d.values for c, _, d in resolved if c.metric == metric])
              for metric in {c.metric for c, _, _ in resolved}}
    return [_result(c, stat, d, judged.get(i), pooled[c.metric]) for i, (c, stat, d) in enumerate(resolved)]


def _result(c: Comparison, stat: MetricStat, d: SeedDifferences, judgement, sd_pooled) -> ClaimResult:
    t = paired_t(d.values, LEVEL)
    margin = c.margin if c.primary else None
    p_tost = tost_p(d.values, margin) if margin is not None and t.n >= 2 else None
    needed = None
    if judgement is not None and judgement.verdict == "inconclusive":
        needed = planned_seeds(sd_pooled, margin, t.diff, judgement.level)
    return ClaimResult(
        name=c.name, metric=c.metric, primary=c.primary, better=c.better, than=c.than, direction=stat.direction,
        diff=float(t.diff), ci=(_finite(t.ci[0]), _finite(t.ci[1])), p=_finite(t.p),
        p_holm=_finite(judgement.p_holm) if judgement else None, margin=margin, p_tost=_finite(p_tost),
        verdict=judgement.verdict if judgement else None, n_seeds=t.n, seeds=d.seeds,
        per_seed=tuple(float(v) for v in d.values), seeds_needed=needed, sd=_finite(t.sd),
        sd_pooled=_finite(sd_pooled) if judgement else None,
        level=_finite(judgement.level) if judgement else None,
        p_tost_holm=_finite(judgement.p_tost_holm) if judgement else None, n_frames=d.n_frames)


def planned_seeds(sd_pooled: Optional[float], margin: Optional[float], diff: float, level: float) -> Optional[int]:
    """A primary comparison's ``seeds_needed``: paired seeds for :data:`POWER` at its ``level``
    against a true difference of its ``margin`` (the observed ``diff`` without one), when the per-seed
    differences spread like ``sd_pooled``; ``None`` ("> 50", or no spread to plan with)."""
    if sd_pooled is None or level is None:
        return None
    return seeds_needed(sd_pooled, margin if margin is not None else diff, level, POWER)


def ci_contains_zero(ci: tuple[Optional[float], Optional[float]]) -> bool:
    """Whether 0 lies in the closed interval; an undefined bound (None, NaN) counts as containing 0."""
    low, high = (math.nan if v is None else v for v in ci)
    return not (low > 0 or high < 0)


__all__ = ["planned_seeds", "Comparison", "ClaimResult", "SeedDifferences", "RowValues", "TableValues", "evaluate_comparisons",
           "judge_comparisons", "frame_row_values", "row_has_metric", "seed_differences", "row_differences",
           "per_seed_differences", "shared_seeds", "seed_values", "run_values", "pooled_sd",
           "ci_contains_zero", "ALPHA", "LEVEL", "VERDICTS", "METHOD", "Runs", "SeedValues"]
