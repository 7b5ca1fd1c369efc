"""Verdicts on declared comparisons: paired difference, bootstrap CI and p, Holm, verdict. No torch.

A comparison says "row ``better`` beats row ``than`` on ``metric``". Over the seeds both rows share
(paired by seed) and their common test frames, :func:`paired_difference` computes

- ``diff``: the mean over the shared seeds of (better's table value - than's), sign as given, so
  for a ``min`` metric "better is better" means ``diff < 0``;
- a 95% percentile CI and a two-sided p-value of ``diff`` from the hierarchical paired bootstrap
  of :mod:`softennet.report.bootstrap` (seeds, then frames within each, the same draws for both);
- a paired test across seeds from :mod:`scipy.stats`: ``ttest_rel`` from :data:`MIN_SEEDS_TTEST`
  seeds, ``wilcoxon`` from :data:`MIN_SEEDS_WILCOXON` (with fewer, its exact two-sided p cannot go
  below 0.0625); extras only, the verdict uses the bootstrap.

:func:`evaluate_comparisons` does that for every comparison of a report, Holm-corrects the
bootstrap p-values over all of them (:func:`holm`) and gives each a verdict (:func:`decide`).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Mapping, Optional, Sequence

import numpy as np
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests

from softennet.errors import UserError
from softennet.report.bootstrap import (BOOTSTRAP_SEED, N_RESAMPLES, bootstrap_p, percentile_ci,
                                        resample_seed_means, seed_values)
from softennet.report.frame_metrics import FrameTable, MetricStat, get_stat, stack_terms

ALPHA = 0.05
MIN_SEEDS_TTEST = 3
MIN_SEEDS_WILCOXON = 6
VERDICTS = ("supported", "contradicted", "inconclusive")

Runs = Mapping[int, FrameTable]  # seed -> that run's per-frame metrics


@dataclass(frozen=True)
class Comparison:
    """One declared comparison: ``better`` beats ``than`` on ``metric`` (row labels)."""

    name: str
    metric: str
    better: str
    than: str


@dataclass(frozen=True)
class PairedDiff:
    """The statistics of one comparison (before the correction over the report)."""

    diff: float
    ci: tuple[float, float]
    p: float  # bootstrap, two-sided, uncorrected
    n_seeds: int
    n_frames: int
    seeds: tuple[int, ...]
    p_ttest: Optional[float]  # scipy.stats.ttest_rel on the per-seed values; None below MIN_SEEDS_TTEST
    p_wilcoxon: Optional[float]  # scipy.stats.wilcoxon; None below MIN_SEEDS_WILCOXON
    n_resamples: int  # resamples where the difference is defined (all of them, but for an IoU with no pixels)


@dataclass(frozen=True)
class ClaimResult:
    """The record a report lists: the issue's names first, then extras."""

    name: str
    metric: str
    better: str
    than: str
    diff: float
    ci: tuple[float, float]
    p: float
    p_holm: float
    n_seeds: int
    n_frames: int
    verdict: str
    direction: str
    p_ttest: Optional[float]
    p_wilcoxon: Optional[float]
    seeds: tuple[int, ...]
    n_resamples: int

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (``ci`` and ``seeds`` as lists)."""
        out = asdict(self)
        out["ci"], out["seeds"] = list(self.ci), list(self.seeds)
        return out


def shared_seeds(better: Runs, other: Runs, where: str) -> list[int]:
    """The seeds both rows have, sorted; a :class:`UserError` naming ``where`` when there is none."""
    seeds = sorted(set(better) & set(other))
    if not seeds:
        raise UserError(f"{where}: the two rows share no seed (seeds {sorted(better)} and {sorted(other)}); "
                        "a paired comparison needs runs of the same seed in both")
    return seeds


def paired_difference(better: Runs, other: Runs, stat: MetricStat, *, n_resamples: int = N_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED, where: str = "comparison",
                      labels: tuple[str, str] = ("better", "than")) -> PairedDiff:
    """diff, CI, p and the seed-level tests of ``better - other`` on ``stat`` over their shared seeds."""
    seeds = shared_seeds(better, other, where)
    tables = [better[s] for s in seeds] + [other[s] for s in seeds]
    names = [f"{where}: row {label}, seed {s}" for label in labels for s in seeds]
    terms = stack_terms(tables, stat.aggregation, names).reshape(2, len(seeds), -1, stat.aggregation.n_terms)
    per_seed = defined_seed_values(terms, stat, names)  # (2, S)
    draws = resample_seed_means(terms, stat.aggregation, n_resamples, seed)
    differences = draws[:, 0] - draws[:, 1]
    p_ttest, p_wilcoxon = seed_tests(per_seed[0], per_seed[1])
    return PairedDiff(
        diff=float(np.mean(per_seed[0] - per_seed[1])),
        ci=percentile_ci(differences),
        p=bootstrap_p(differences),
        n_seeds=len(seeds),
        n_frames=terms.shape[2],
        seeds=tuple(seeds),
        p_ttest=p_ttest,
        p_wilcoxon=p_wilcoxon,
        n_resamples=int(np.isfinite(differences).sum()),
    )


def defined_seed_values(terms: np.ndarray, stat: MetricStat, names: Sequence[str]) -> np.ndarray:
    """(rows, S) table values of (rows, S, F, k) terms; a :class:`UserError` naming the run (``names``
    in row-major order) whose value is undefined (e.g. an IoU of a class absent from every frame)."""
    values = seed_values(terms, stat.aggregation)
    if not np.isfinite(values).all():
        row, i = np.argwhere(~np.isfinite(values))[0]
        raise UserError(f"{names[row * values.shape[1] + i]}: {stat.name} is undefined over its test frames")
    return values


def seed_tests(better: np.ndarray, other: np.ndarray) -> tuple[Optional[float], Optional[float]]:
    """Two-sided p of scipy's paired t-test and Wilcoxon signed-rank test on the per-seed values,
    each ``None`` with too few seeds or when undefined (every seed's difference the same)."""
    differences = better - other
    n = differences.size
    if n < MIN_SEEDS_TTEST or np.ptp(differences) == 0:
        return None, None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p_ttest = _finite_or_none(scipy_stats.ttest_rel(better, other).pvalue)
        p_wilcoxon = (_finite_or_none(scipy_stats.wilcoxon(better, other).pvalue)
                      if n >= MIN_SEEDS_WILCOXON else None)
    return p_ttest, p_wilcoxon


def _finite_or_none(value) -> Optional[float]:
    value = float(value)
    return value if math.isfinite(value) else None


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (statsmodels ``multipletests(method="holm")``), in order."""
    if len(pvalues) == 0:
        return []
    return [float(p) for p in multipletests(np.asarray(pvalues, dtype=np.float64), alpha=ALPHA, method="holm")[1]]


def ci_contains_zero(ci: tuple[float, float]) -> bool:
    low, high = ci
    return not (low > 0 or high < 0)  # NaN bounds count as containing 0


def decide(diff: float, ci: tuple[float, float], p_holm: float, direction: str, alpha: float = ALPHA) -> str:
    """``supported`` (corrected p < alpha and the better row is better), ``contradicted`` (corrected
    p < alpha and the other row is better), ``inconclusive`` otherwise, and always when the CI
    contains 0 (whatever p says)."""
    if direction not in ("min", "max"):
        raise ValueError(f"direction: expected 'min' or 'max', got {direction!r}")
    if ci_contains_zero(ci) or not (p_holm < alpha) or diff == 0 or not math.isfinite(diff):
        return "inconclusive"
    better_wins = diff < 0 if direction == "min" else diff > 0
    return "supported" if better_wins else "contradicted"


def evaluate_comparisons(comparisons: Sequence[Comparison], runs: Mapping[str, Runs],
                         stats: Optional[Mapping[str, MetricStat]] = None, *, n_resamples: int = N_RESAMPLES,
                         seed: int = BOOTSTRAP_SEED, alpha: float = ALPHA) -> list[ClaimResult]:
    """Every comparison of a report, Holm-corrected over all of them, in the order given.

    ``runs``: row label -> seed -> :class:`FrameTable`; ``stats``: metric name -> :class:`MetricStat`
    (default: :func:`~softennet.report.frame_metrics.default_metric_stats`). Each comparison uses
    the same bootstrap ``seed``, so adding one does not change the others' draws.
    """
    computed = []
    for c in comparisons:
        where = f"claim {c.name!r} ({c.better} vs {c.than}, {c.metric})"
        for label in (c.better, c.than):
            if label not in runs:
                raise UserError(f"{where}: no runs of row {label!r} (rows: {', '.join(runs)})")
        stat = get_stat(stats, c.metric, where)
        computed.append((c, stat, paired_difference(runs[c.better], runs[c.than], stat, n_resamples=n_resamples,
                                                    seed=seed, where=where, labels=(c.better, c.than))))
    corrected = holm([d.p for _, _, d in computed])
    return [
        ClaimResult(name=c.name, metric=c.metric, better=c.better, than=c.than, diff=d.diff, ci=d.ci, p=d.p,
                    p_holm=p_holm, n_seeds=d.n_seeds, n_frames=d.n_frames,
                    verdict=decide(d.diff, d.ci, p_holm, stat.direction, alpha), direction=stat.direction,
                    p_ttest=d.p_ttest, p_wilcoxon=d.p_wilcoxon, seeds=d.seeds, n_resamples=d.n_resamples)
        for (c, stat, d), p_holm in zip(computed, corrected)
    ]
