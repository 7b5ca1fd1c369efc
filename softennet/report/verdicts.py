"""Verdicts on declared comparisons from the per-seed paired differences. No torch.

A comparison says "row ``better`` beats row ``than`` on ``metric``". Over the seeds both rows share
(paired by seed), :func:`per_seed_differences` gives ``d_s`` = better's table value minus than's,
each over all the run's test frames (an IoU from the summed confusion counts), one per seed s: the
training runs are the replicates. :func:`evaluate_comparisons` then, for a report's comparisons:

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
from dataclasses import asdict, dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from softennet.errors import UserError
from softennet.report.frame_metrics import FrameTable, MetricStat, get_stat, stack_terms
from softennet.report.seed_stats import MIN_SEEDS, judge_family_detail, paired_t, seeds_needed, tost_p

ALPHA = 0.05
LEVEL = 0.95
POWER = 0.8
VERDICTS = ("supported", "contradicted", "equivalent", "inconclusive", "too few seeds")
METHOD = "seed-level paired t"  # report.json statistics.method; the README check reads it

Runs = Mapping[int, FrameTable]  # seed -> that run's per-frame metrics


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
    n_frames: int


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
    n_frames: int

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


def defined_seed_values(terms: np.ndarray, stat: MetricStat, names: Sequence[str]) -> np.ndarray:
    """(rows, S) table values of (rows, S, F, k) terms; a :class:`UserError` naming the run (``names``
    in row-major order) whose value is undefined (e.g. an IoU of a class absent from every frame)."""
    values = seed_values(terms, stat.aggregation)
    if not np.isfinite(values).all():
        row, i = np.argwhere(~np.isfinite(values))[0]
        raise UserError(f"{names[row * values.shape[1] + i]}: {stat.name} is undefined over its test frames")
    return values


def per_seed_differences(better: Runs, other: Runs, stat: MetricStat, *, where: str = "comparison",
                         labels: tuple[str, str] = ("better", "than")) -> SeedDifferences:
    """``d_s`` = better's table value of ``stat`` minus other's, for each seed both rows have."""
    seeds = shared_seeds(better, other, where)
    tables = [better[s] for s in seeds] + [other[s] for s in seeds]
    names = [f"{where}: row {label}, seed {s}" for label in labels for s in seeds]
    terms = stack_terms(tables, stat.aggregation, names).reshape(2, len(seeds), -1, stat.aggregation.n_terms)
    values = defined_seed_values(terms, stat, names)  # (2, S)
    return SeedDifferences(tuple(seeds), values[0] - values[1], terms.shape[2])


def pooled_sd(differences: Sequence[np.ndarray]) -> Optional[float]:
    """sqrt(sum (n_i - 1) s_i^2 / sum (n_i - 1)) over the arrays with two values or more; None if none."""
    df = sum(d.size - 1 for d in differences if d.size > 1)
    if df == 0:
        return None
    return math.sqrt(sum(float(np.sum((d - d.mean()) ** 2)) for d in differences if d.size > 1) / df)


def _resolve(comparisons: Sequence[Comparison], runs: Mapping[str, Runs], stats) -> list:
    """(comparison, stat, SeedDifferences) of each comparison, with the errors naming the claim."""
    out = []
    for c in comparisons:
        where = f"claim {c.name!r} ({c.better} vs {c.than}, {c.metric})"
        for label in (c.better, c.than):
            if label not in runs:
                raise UserError(f"{where}: no runs of row {label!r} (rows: {', '.join(runs)})")
        stat = get_stat(stats, c.metric, where)
        out.append((c, stat, per_seed_differences(runs[c.better], runs[c.than], stat, where=where,
                                                  labels=(c.better, c.than))))
    return out


def evaluate_comparisons(comparisons: Sequence[Comparison], runs: Mapping[str, Runs],
                         stats: Optional[Mapping[str, MetricStat]] = None, *, alpha: float = ALPHA) -> list[ClaimResult]:
    """Every comparison of a report, in the order given; the primary ones judged as one family at
    family-wise level ``alpha`` (a sequential procedure passes the level it spends on this look).

    ``runs``: row label -> seed -> :class:`FrameTable`; ``stats``: metric name -> :class:`MetricStat`
    (default: :func:`~softennet.report.frame_metrics.default_metric_stats`).
    """
    resolved = _resolve(comparisons, runs, stats)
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
    if judgement is not None and judgement.verdict == "inconclusive" and sd_pooled is not None:
        needed = seeds_needed(sd_pooled, margin if margin is not None else t.diff, judgement.level, POWER)
    return ClaimResult(
        name=c.name, metric=c.metric, primary=c.primary, better=c.better, than=c.than, direction=stat.direction,
        diff=float(t.diff), ci=(_finite(t.ci[0]), _finite(t.ci[1])), p=_finite(t.p),
        p_holm=_finite(judgement.p_holm) if judgement else None, margin=margin, p_tost=_finite(p_tost),
        verdict=judgement.verdict if judgement else None, n_seeds=t.n, seeds=d.seeds,
        per_seed=tuple(float(v) for v in d.values), seeds_needed=needed, sd=_finite(t.sd),
        sd_pooled=_finite(sd_pooled) if judgement else None,
        level=_finite(judgement.level) if judgement else None,
        p_tost_holm=_finite(judgement.p_tost_holm) if judgement else None, n_frames=d.n_frames)


def ci_contains_zero(ci: tuple[Optional[float], Optional[float]]) -> bool:
    """Whether 0 lies in the closed interval; an undefined bound (None, NaN) counts as containing 0."""
    low, high = (math.nan if v is None else v for v in ci)
    return not (low > 0 or high < 0)


__all__ = ["Comparison", "ClaimResult", "SeedDifferences", "evaluate_comparisons", "per_seed_differences",
           "shared_seeds", "seed_values", "defined_seed_values", "pooled_sd", "ci_contains_zero", "ALPHA",
           "LEVEL", "VERDICTS", "METHOD", "Runs"]
