"""The verdicts are calibrated: simulated per-frame tables with a known truth
(softennet.report.simulate) go through the report's own functions (FrameTable -> stack_terms ->
seed_values -> per-seed differences -> t_arrays / tost_arrays -> judge_from_p, the kernels under
evaluate_comparisons), and the 95% intervals cover the truth, a true difference of 0 is rarely
called supported or contradicted, and a report of 15 null primary comparisons rarely holds any
false verdict. Fixed seeds: deterministic. The coverage table in docs/verdicts.md is these numbers.
"""
from __future__ import annotations

import numpy as np
import pytest

from softennet.report.frame_metrics import default_metric_stats
from softennet.report.seed_stats import judge_from_p, t_arrays, tost_arrays
from softennet.report.simulate import Scenario, seed_differences, simulate
from softennet.report.verdicts import Comparison, evaluate_comparisons

STATS = default_metric_stats()
METRICS = ("abs_rel", "lumen_iou")
N_SETS = 2000  # per setting and metric: a 5% rate over both metrics' 4000 comparisons has sd 0.35 points
N_REPORTS = 1000
SETTINGS = [(s, rho, ratio) for s in (3, 5, 8) for rho in (0.0, 0.9) for ratio in (0.0, 4.0)]
ALPHA = 0.05


def _verdicts(d: np.ndarray, direction: str, margin=None, alpha: float = ALPHA) -> list[str]:
    """One comparison per data set (a family of one): (n_sets, S) differences -> verdict words."""
    t = t_arrays(d)
    tost = tost_arrays(d, margin) if margin is not None else [None] * len(d)
    return [judge_from_p([p], [diff], [None if q is None else float(q)], [direction], [d.shape[1]], alpha)[0].verdict
            for p, diff, q in zip(t["p"], t["diff"], tost)]


@pytest.fixture(scope="module")
def null_sets():
    """(S, rho, ratio) -> {metric: (N_SETS, S) per-seed differences} at a true difference of 0."""
    rng = np.random.default_rng(22)
    out = {}
    for s, rho, ratio in SETTINGS:
        sim = simulate(Scenario(s, rho=rho, seed_ratio=ratio, n_sequences=2), N_SETS, rng)  # 2 x 10 frames
        out[s, rho, ratio] = {m: seed_differences(sim, STATS[m]) for m in METRICS}
    return out


@pytest.mark.parametrize("setting", SETTINGS, ids=[f"S{s}-rho{r}-ratio{q:g}" for s, r, q in SETTINGS])
def test_intervals_cover_and_a_null_difference_is_rarely_judged(null_sets, setting):
    words = []
    for metric in METRICS:
        d = null_sets[setting][metric]
        t = t_arrays(d)
        coverage = np.mean((t["low"] <= 0) & (0 <= t["high"]))
        assert 0.93 <= coverage <= 0.97, (setting, metric, coverage)
        words += _verdicts(d, STATS[metric].direction)
    false = np.mean([w in ("supported", "contradicted") for w in words])  # over the setting's comparisons
    assert false <= 0.06, (setting, false)
    assert set(words) <= {"supported", "contradicted", "inconclusive"}


def test_intervals_cover_a_true_difference_that_is_not_zero():
    rng = np.random.default_rng(23)
    for s in (3, 8):
        sc = Scenario(s, true_diff=0.03, rho=0.9, seed_ratio=4.0)
        t = t_arrays(seed_differences(simulate(sc, N_SETS, rng, lumen=False), STATS["abs_rel"]))
        coverage = np.mean((t["low"] <= 0.03) & (0.03 <= t["high"]))
        assert 0.93 <= coverage <= 0.97, (s, coverage)


def test_equivalence_at_the_margin_is_rarely_claimed():
    """A true difference of exactly the margin is not equivalent: TOST says so at most alpha of the time."""
    rng = np.random.default_rng(24)
    sc = Scenario(5, true_diff=0.02, rho=0.9, seed_ratio=1.0)
    d = seed_differences(simulate(sc, N_SETS, rng, lumen=False), STATS["abs_rel"])
    words = _verdicts(d, "min", margin=0.02)
    assert np.mean([w == "equivalent" for w in words]) <= 0.06
    assert np.mean([w == "contradicted" for w in words]) > 0.1  # and it is sometimes found different


@pytest.mark.parametrize("n_seeds", [3, 5, 8])
def test_a_report_of_15_null_primary_comparisons_rarely_holds_a_false_verdict(n_seeds):
    """1000 reports, each 15 primary comparisons at a true difference of 0, with margins (so the
    equivalence tests are in the family too): any supported or contradicted is a false verdict."""
    rng = np.random.default_rng(25 + n_seeds)
    sc = Scenario(n_seeds, rho=0.9, seed_ratio=4.0)
    margin = 1.5 * np.sqrt(2 * (sc.seed_sd ** 2 + sc.frame_level_sd ** 2))  # 1.5 sd of d, as abs_rel's 0.01
    d = np.stack([seed_differences(simulate(sc, N_REPORTS, rng, lumen=False), STATS["abs_rel"])
                  for _ in range(15)], axis=1)
    t, tost = t_arrays(d), tost_arrays(d, margin)  # (reports, 15)
    false, equivalent = 0, 0
    for report in range(N_REPORTS):
        words = [j.verdict for j in judge_from_p(list(t["p"][report]), list(t["diff"][report]),
                                                 [float(q) for q in tost[report]], ["min"] * 15, [n_seeds] * 15)]
        false += any(w in ("supported", "contradicted") for w in words)
        equivalent += words.count("equivalent")
    assert false / N_REPORTS <= 0.07, false / N_REPORTS
    assert equivalent > 0  # the equivalence half of the family is exercised


def test_the_bulk_path_is_the_report_path():
    """The vectorised path above gives evaluate_comparisons' numbers on the same simulated runs."""
    rng = np.random.default_rng(26)
    sim = simulate(Scenario(4, rho=0.9, seed_ratio=4.0), 6, rng)
    for metric in METRICS:
        d = seed_differences(sim, STATS[metric])
        t = t_arrays(d)
        words = _verdicts(d, STATS[metric].direction, margin=0.02)
        for i in range(sim.n_sets):
            (r,) = evaluate_comparisons([Comparison("c", metric, "A", "B", True, 0.02)], sim.runs(i))
            assert r.per_seed == pytest.approx(tuple(d[i]), abs=1e-12)
            assert (r.diff, *r.ci, r.p) == pytest.approx((t["diff"][i], t["low"][i], t["high"][i], t["p"][i]),
                                                         rel=1e-12, abs=1e-15)
            assert r.verdict == words[i]
