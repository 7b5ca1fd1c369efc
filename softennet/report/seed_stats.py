"""Seed-level statistics of paired comparisons: t interval and test, TOST, Holm, verdicts, power. No torch.

The datum of a comparison is ``d``, the per-seed paired differences (1-D, one value per seed both
rows were trained with: A's table value on all its test frames minus B's). Training runs are the
replicates, so every interval and test here has ``n - 1`` degrees of freedom, ``n = len(d)``.

- :func:`paired_t`: the mean of ``d``, its Student t interval and the two-sided p of the t test
  of "mean 0" (``scipy.stats.ttest_1samp``);
- :func:`tost_p`: two one-sided t tests of "the mean lies outside (-margin, +margin)";
- :func:`holm_reject`: Holm over one family (``statsmodels`` ``multipletests``);
- :func:`judge_family`, :func:`judge_family_detail`: the verdicts of one family of primary
  comparisons (difference and equivalence tests together, see :func:`judge_family_detail`);
- :func:`seeds_needed`: paired seeds for 80% power of the two-sided t test (noncentral t).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests

MIN_SEEDS = 3  # fewer paired seeds than this: "too few seeds", never any other verdict
MAX_SEEDS_NEEDED = 50  # seeds_needed past this is None ("> 50")
VERDICT_WORDS = ("supported", "contradicted", "equivalent", "inconclusive", "too few seeds")
TOO_FEW = "too few seeds"


@dataclass(frozen=True)
class TResult:
    """Mean ``diff`` of the per-seed differences, its t interval ``ci``, two-sided ``p`` of mean 0,
    sample sd (n - 1) and ``n``. NaN fields (``n`` kept) below two seeds."""

    diff: float
    ci: tuple[float, float]
    p: float
    sd: float
    n: int


def _as_differences(d, ndim: Optional[int] = 1) -> np.ndarray:
    values = np.asarray(d, dtype=np.float64)
    if ndim is not None and values.ndim != ndim:
        raise ValueError(f"d: expected a 1-D array of per-seed differences, got shape {values.shape}")
    if values.ndim == 0:
        raise ValueError("d: expected an array of per-seed differences (seeds on the last axis), got a scalar")
    if not np.isfinite(values).all():
        raise ValueError(f"d: expected finite per-seed differences, got {values.tolist()}")
    return values


def t_arrays(d, level: float = 0.95) -> dict[str, np.ndarray]:
    """:func:`paired_t` over many data sets at once: ``d`` (..., n), seeds on the last axis ->
    ``{"diff", "low", "high", "p", "sd"}``, each (...). The p is ``scipy.stats.ttest_1samp``'s
    (two-sided, mean 0); the rules for zero spread and ``n < 2`` are :func:`paired_t`'s."""
    values = _as_differences(d, ndim=None)
    n = values.shape[-1]
    shape = values.shape[:-1]
    if n < 2:
        diff = values[..., 0] if n else np.full(shape, math.nan)
        nan = np.full(shape, math.nan)
        return {"diff": diff, "low": nan, "high": nan.copy(), "p": nan.copy(), "sd": nan.copy()}
    constant = np.ptp(values, axis=-1) == 0  # exact: a mean of equal floats need not equal them
    diff = np.where(constant, values[..., 0], values.mean(axis=-1))
    sd = np.where(constant, 0.0, values.std(axis=-1, ddof=1))
    half = scipy_stats.t.ppf((1 + level) / 2, n - 1) * sd / math.sqrt(n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # near-constant d: scipy warns, the value stands
        p = np.asarray(scipy_stats.ttest_1samp(values, 0.0, axis=-1).pvalue, dtype=np.float64)
    p = np.where(constant, np.where(diff == 0, 1.0, 0.0), p)
    return {"diff": diff, "low": diff - half, "high": diff + half, "p": p, "sd": sd}


def paired_t(d, level: float = 0.95) -> TResult:
    """Student t interval (n - 1 df) and paired t test's two-sided p on the per-seed differences ``d``.

    Zero spread (every seed's difference the same): the interval is that value, p is 1 when it is
    0 and 0 otherwise (the limit of the test). ``n < 2``: NaN ``ci``/``p``/``sd`` (``diff`` is the
    one value, or NaN with none), never an error.
    """
    values = _as_differences(d)
    r = {k: float(v[0]) for k, v in t_arrays(values[None], level).items()}
    return TResult(r["diff"], (r["low"], r["high"]), r["p"], r["sd"], values.size)


def tost_arrays(d, margin) -> np.ndarray:
    """:func:`tost_p` over many data sets at once: ``d`` (..., n) -> (...); ``margin`` a number or
    an array broadcasting to (...)."""
    margin = np.asarray(margin, dtype=np.float64)
    if not (margin > 0).all():
        raise ValueError(f"margin: expected a positive number, got {margin.tolist()!r}")
    values = _as_differences(d, ndim=None)
    n = values.shape[-1]
    if n < 2:
        return np.full(np.broadcast(values[..., 0], margin).shape, math.nan)
    constant = np.ptp(values, axis=-1) == 0
    diff = np.where(constant, values[..., 0], values.mean(axis=-1))
    se = np.where(constant, 1.0, values.std(axis=-1, ddof=1) / math.sqrt(n))
    p_lower = scipy_stats.t.sf((diff + margin) / se, n - 1)  # H0: mean <= -margin
    p_upper = scipy_stats.t.cdf((diff - margin) / se, n - 1)  # H0: mean >= +margin
    return np.where(constant, np.where(np.abs(diff) < margin, 0.0, 1.0), np.maximum(p_lower, p_upper))


def tost_p(d, margin: float) -> float:
    """p of the two one-sided t tests (Schuirmann) that the mean of ``d`` lies in (-margin, +margin):
    the larger of the p of "mean <= -margin" against "mean > -margin" and of "mean >= +margin"
    against "mean < +margin" (n - 1 df). Rejecting at level a is the (1 - 2a) t interval inside
    (-margin, +margin). NaN below two seeds; zero spread: 0 inside the margin, 1 outside."""
    if not (isinstance(margin, (int, float)) and margin > 0):
        raise ValueError(f"margin: expected a positive number, got {margin!r}")
    return float(tost_arrays(_as_differences(d)[None], margin)[0])


def holm_reject(pvalues: Sequence[float], alpha: float) -> list[bool]:
    """Holm's step-down over one family at family-wise level ``alpha`` (statsmodels ``multipletests``)."""
    if len(pvalues) == 0:
        return []
    return [bool(r) for r in multipletests(np.asarray(pvalues, dtype=np.float64), alpha=alpha, method="holm")[0]]


@dataclass(frozen=True)
class Judgement:
    """One primary comparison's verdict and the numbers behind it.

    ``p_holm`` / ``p_tost_holm``: adjusted p of the difference / equivalence hypothesis in the
    family's step-down (reject when <= alpha); ``level``: the nominal level the comparison's next
    test faces in the step-down (alpha / number of comparisons still open when it stopped; its
    own rejection level when decided), the level :func:`seeds_needed` is computed at. NaN /
    ``None`` for a comparison with too few seeds (outside the family)."""

    verdict: str
    p: float
    p_holm: float
    p_tost: Optional[float]
    p_tost_holm: Optional[float]
    level: float
    n: int


def _margins(margins, k: int) -> list[Optional[float]]:
    listed = list(margins) if isinstance(margins, (list, tuple)) else [margins] * k
    if len(listed) != k:
        raise ValueError(f"margins: expected {k} values (one per comparison), got {len(listed)}")
    for m in listed:
        if m is not None and not m > 0:
            raise ValueError(f"margins: expected positive numbers or None, got {m!r}")
    return listed


def judge_family_detail(diffs: Sequence, directions: Sequence[str],
                        margins: Union[None, float, Sequence[Optional[float]]] = None, alpha: float = 0.05,
                        min_seeds: int = MIN_SEEDS) -> list[Judgement]:
    """The verdicts of one family of primary comparisons (see :func:`judge_family`), with their numbers.

    The family: every comparison with at least ``min_seeds`` paired seeds (the others get
    ``"too few seeds"`` and take no part). Each has the difference hypothesis H0: mean(d) = 0 (t
    test, p of :func:`paired_t`) and, with a margin m, the non-equivalence hypothesis
    H0': |mean(d)| >= m (p of :func:`tost_p`). The two cannot both be true (m > 0), which is what
    the step-down uses: all hypotheses of the family are sorted by p and tested in that order at
    ``alpha / t``, where ``t`` is the number of comparisons that still have an unrejected
    hypothesis; the first that fails stops it. Without margins ``t`` counts the unrejected
    hypotheses and this is Holm's procedure exactly. Family-wise error, over both kinds of
    verdict and any dependence: when the first true null is rejected, every comparison holding
    a true null still has one open, so ``t >= k0`` (the number of true nulls), and that needs some
    true null with ``p <= alpha / k0``: probability at most ``alpha`` (Bonferroni). This is
    Shaffer's (1986) step-down with the logical constraint "at most one true null per comparison".

    Verdicts: H0 rejected -> ``"supported"`` when the difference goes the declared way
    (``direction`` "min": d < 0; "max": d > 0), else ``"contradicted"`` (a difference found
    wins over equivalence: its sign is the stronger statement); else H0' rejected ->
    ``"equivalent"``; else ``"inconclusive"``.
    """
    k = len(diffs)
    margin_of = _margins(margins, k)
    tested = [paired_t(d) for d in diffs]
    tost = [tost_p(d, m) if m is not None and t.n >= 2 else None for d, m, t in zip(diffs, margin_of, tested)]
    return judge_from_p([t.p for t in tested], [t.diff for t in tested], tost, directions,
                        [t.n for t in tested], alpha, min_seeds)


def judge_from_p(p: Sequence[float], diff: Sequence[float], p_tost: Sequence[Optional[float]],
                 directions: Sequence[str], n: Sequence[int], alpha: float = 0.05,
                 min_seeds: int = MIN_SEEDS) -> list[Judgement]:
    """:func:`judge_family_detail` from each comparison's t test ``p``, mean ``diff``, TOST p
    (``None`` without a margin) and number of paired seeds ``n`` (what a vectorised caller, such
    as the calibration tests, computes with :func:`t_arrays` and :func:`tost_arrays`)."""
    k = len(p)
    if not len(diff) == len(p_tost) == len(directions) == len(n) == k:
        raise ValueError(f"judge_from_p: expected {k} values of each of diff, p_tost, directions and n")
    for direction in directions:
        if direction not in ("min", "max"):
            raise ValueError(f"directions: expected 'min' or 'max', got {direction!r}")
    family = [i for i in range(k) if n[i] >= min_seeds]
    hypotheses = [(p[i], i, "diff") for i in family] + [(p_tost[i], i, "tost") for i in family
                                                         if p_tost[i] is not None]
    adjusted, levels = _step_down(hypotheses, alpha)
    out = []
    for i in range(k):
        if i not in levels:
            out.append(Judgement(TOO_FEW, p[i], math.nan, p_tost[i], None, math.nan, n[i]))
            continue
        p_holm, p_tost_holm = adjusted[i, "diff"], adjusted.get((i, "tost"))
        if p_holm <= alpha:
            wins = diff[i] < 0 if directions[i] == "min" else diff[i] > 0
            verdict = "supported" if wins else "contradicted"
        elif p_tost_holm is not None and p_tost_holm <= alpha:
            verdict = "equivalent"
        else:
            verdict = "inconclusive"
        out.append(Judgement(verdict, p[i], p_holm, p_tost[i], p_tost_holm, levels[i], n[i]))
    return out


def _step_down(hypotheses: list[tuple[float, int, str]], alpha: float):
    """``({(comparison, kind): adjusted p}, {comparison: level})`` of the ``(p, comparison, kind)``
    hypotheses (see :func:`judge_family_detail`). ``p_adj(j) = max over l <= j of min(1, t_l * p(l))``
    in sorted order, ``t_l`` the comparisons with a hypothesis at sorted position l or later. A
    comparison's level: ``alpha / t_l`` at the position of its first rejected hypothesis, else the
    step-down's stopping level ``alpha / t_s``."""
    order = sorted(range(len(hypotheses)), key=lambda j: (hypotheses[j][0], j))
    last_position = {}
    for position, j in enumerate(order):
        last_position[hypotheses[j][1]] = position
    closed_after = np.bincount(list(last_position.values()), minlength=len(order)).cumsum()  # last place <= l
    adjusted, levels, running, stop_level = {}, {}, 0.0, None
    for position, j in enumerate(order):
        p, i, kind = hypotheses[j]
        open_comparisons = len(last_position) - (int(closed_after[position - 1]) if position else 0)
        level = alpha / open_comparisons
        running = max(running, min(1.0, open_comparisons * p))
        adjusted[i, kind] = running
        if running <= alpha:
            levels.setdefault(i, level)
        elif stop_level is None:
            stop_level = level
    for i in last_position:
        levels.setdefault(i, stop_level)
    return adjusted, levels


def judge_family(diffs: Sequence, directions: Sequence[str],
                 margins: Union[None, float, Sequence[Optional[float]]] = None, alpha: float = 0.05,
                 min_seeds: int = MIN_SEEDS) -> list[str]:
    """The verdict words of one family of primary comparisons (a report's, or one look's).

    ``diffs``: per comparison, the per-seed differences (A minus B, one per paired seed);
    ``directions``: "min" / "max" (lower / higher is better, so "A is better" is d < 0 / d > 0);
    ``margins``: one float or None for all, or one each (None: no equivalence test). Words:
    ``supported``, ``contradicted``, ``equivalent``, ``inconclusive`` and, below ``min_seeds``
    paired seeds, ``too few seeds``. The family-wise error over all verdicts of the family is at
    most ``alpha``; the procedure is :func:`judge_family_detail`'s.
    """
    return [j.verdict for j in judge_family_detail(diffs, directions, margins, alpha, min_seeds)]


def t_test_power(n: int, effect_size: float, alpha: float) -> float:
    """Power of the two-sided one-sample t test with ``n`` values at level ``alpha`` when the true
    mean is ``effect_size`` standard deviations from 0 (noncentral t, n - 1 df)."""
    df, nc = n - 1, math.sqrt(n) * abs(effect_size)
    critical = float(scipy_stats.t.ppf(1 - alpha / 2, df))
    upper = float(scipy_stats.nct.sf(critical, df, nc))
    if not math.isfinite(upper):
        upper = 1.0 - float(scipy_stats.nct.cdf(critical, df, nc))
    lower = float(scipy_stats.nct.cdf(-critical, df, nc))
    # scipy's noncentral t gives NaN for some far tails; this one is below alpha / 2 (nc >= 0) and,
    # there, below 1e-15: take it as 0
    return upper + (lower if math.isfinite(lower) else 0.0)


def seeds_needed(sd: float, effect: float, alpha: float, power: float = 0.8, cap: int = MAX_SEEDS_NEEDED,
                 min_n: int = MIN_SEEDS) -> Optional[int]:
    """Smallest number of paired seeds n (``min_n`` <= n <= ``cap``) at which the two-sided paired t
    test at level ``alpha`` has at least ``power`` against a true difference ``effect`` when the
    per-seed differences spread with standard deviation ``sd``; ``None`` ("> cap") when even
    ``cap`` seeds fall short, or when ``effect`` is 0 or undefined. ``sd == 0``: ``min_n``."""
    if not (math.isfinite(effect) and math.isfinite(sd)) or effect == 0:
        return None
    if sd == 0:
        return min_n
    effect_size = abs(effect) / sd
    for n in range(max(min_n, 2), cap + 1):
        if t_test_power(n, effect_size, alpha) >= power:
            return n
    return None


__all__ = ["TResult", "Judgement", "paired_t", "tost_p", "holm_reject", "judge_family", "judge_family_detail",
           "judge_from_p", "t_arrays", "tost_arrays", "seeds_needed", "t_test_power", "MIN_SEEDS", "MAX_SEEDS_NEEDED", "VERDICT_WORDS", "TOO_FEW"]
