"""The verdicts are calibrated: simulated per-frame tables with a known truth
(softennet.report.simulate) go through the report's own functions (FrameTable -> stack_terms ->
seed_values -> per-seed differences -> t_arrays / tost_arrays -> judge_from_p, the kernels under
evaluate_comparisons), and the 95% intervals cover the truth, a true difference of 0 is rarely
called supported or contradicted, and a report of 15 null primary comparisons rarely holds any
false verdict. Fixed seeds: deterministic. scripts/calibration_table.py prints these numbers
(docs/verdicts.md's table).
"""
from __future__ import annotations

import numpy as np
import pytest

from softennet.report.frame_metrics import default_metric_stats
from softennet.report.seed_stats import t_arrays
from softennet.report.simulate import (Scenario, coverage, d_sd, false_verdict_share, null_reports, seed_differences,
                                       simulate, single_verdicts)
from softennet.report.verdicts import Comparison, evaluate_comparisons

STATS = default_metric_stats()
METRICS = ("abs_rel", "lumen_iou")
N_SETS = 2000  # per setting and metric: a 5% rate over both metrics' 4000 comparisons has sd 0.35 points
N_REPORTS = 1000
SETTINGS = [(s, rho, ratio) for s in (3, 5, 8) for rho in (0.0, 0.9) for ratio in (0.0, 4.0)]
SEED = 22


def null_settings(n_sets: int = N_SETS, seed: int = SEED):
    """(S, rho, ratio) -> {metric: (n_sets, S) per-seed differences} at a true difference of 0
    (2 sequences of 10 frames per test set)."""
    rng = np.random.default_rng(seed)
    out = {}
    for s, rho, ratio in SETTINGS:
        sim = simulate(Scenario(s, rho=rho, seed_ratio=ratio, n_sequences=2), n_sets, rng)
        out[s, rho, ratio] = {m: seed_differences(sim, STATS[m]) for m in METRICS}
    return out


@pytest.fixture(scope="module")
def null_sets():
    return null_settings()


@pytest.mark.parametrize("setting", SETTINGS, ids=[f"S{s}-rho{r}-ratio{q:g}" for s, r, q in SETTINGS])
def test_intervals_cover_and_a_null_difference_is_rarely_judged(null_sets, setting):
    words = []
    for metric in METRICS:
        d = null_sets[setting][metric]
        assert 0.93 <= coverage(d, 0.0) <= 0.97, (setting, metric, coverage(d, 0.0))
        words += single_verdicts(d, STATS[metric].direction)
    assert false_verdict_share(words) <= 0.06, (setting, false_verdict_share(words))  # the setting's comparisons
    assert set(words) <= {"supported", "contradicted", "inconclusive"}


def test_intervals_cover_a_true_difference_that_is_not_zero():
    rng = np.random.default_rng(SEED + 1)
    for s in (3, 8):
        sc = Scenario(s, true_diff=0.03, rho=0.9, seed_ratio=4.0)
        share = coverage(seed_differences(simulate(sc, N_SETS, rng, lumen=False), STATS["abs_rel"]), 0.03)
        assert 0.93 <= share <= 0.97, (s, share)


def test_equivalence_at_the_margin_is_rarely_claimed():
    """A true difference of exactly the margin is not equivalent: TOST says so at most alpha of the time."""
    rng = np.random.default_rng(SEED + 2)
    sc = Scenario(5, true_diff=0.02, rho=0.9, seed_ratio=1.0)
    words = single_verdicts(seed_differences(simulate(sc, N_SETS, rng, lumen=False), STATS["abs_rel"]), "min",
                            margin=0.02)
    assert np.mean([w == "equivalent" for w in words]) <= 0.06
    assert np.mean([w == "contradicted" for w in words]) > 0.1  # and it is sometimes found different


@pytest.mark.parametrize("n_seeds", [3, 5, 8])
def test_a_report_of_15_null_primary_comparisons_rarely_holds_a_false_verdict(n_seeds):
    """1000 reports, each 15 primary comparisons at a true difference of 0, with margins (so the
    equivalence tests are in the family too): any supported or contradicted is a false verdict."""
    sc = Scenario(n_seeds, rho=0.9, seed_ratio=4.0)
    false, equivalent = null_reports(sc, 15, N_REPORTS, np.random.default_rng(SEED + n_seeds),
                                     margin=1.5 * d_sd(sc))  # 1.5 sd of d, as abs_rel's 0.01 is of 0.0065
    assert false <= 0.07, false
    assert equivalent > 0  # the equivalence half of the family is exercised


def test_the_bulk_path_is_the_report_path():
    """The vectorised path above gives evaluate_comparisons' numbers on the same simulated runs."""
    rng = np.random.default_rng(SEED + 3)
    sim = simulate(Scenario(4, rho=0.9, seed_ratio=4.0), 6, rng)
    for metric in METRICS:
        d = seed_differences(sim, STATS[metric])
        t = t_arrays(d)
        words = single_verdicts(d, STATS[metric].direction, margin=0.02)
        for i in range(sim.n_sets):
            (r,) = evaluate_comparisons([Comparison("c", metric, "A", "B", True, 0.02)], sim.runs(i))
            assert r.per_seed == pytest.approx(tuple(d[i]), abs=1e-12)
            assert (r.diff, *r.ci, r.p) == pytest.approx((t["diff"][i], t["low"][i], t["high"][i], t["p"][i]),
                                                         rel=1e-12, abs=1e-15)
            assert r.verdict == words[i]


def test_the_simulator_has_the_structure_it_states():
    """Frame-level sd (closed form) against the simulated spread of a run's value with no training
    effect; the seed ratio sets the training spread; a null IoU difference has mean 0."""
    rng = np.random.default_rng(SEED + 4)
    sc = Scenario(2, rho=0.9, seed_ratio=0.0)
    sim = simulate(sc, 4000, rng)
    values = sim.columns["abs_rel"].mean(axis=-1)  # (sets, rows, seeds): each run's table value
    within = values - values.mean(axis=(1, 2), keepdims=True)  # the frames' difficulty is shared by the runs
    assert np.sqrt((within ** 2).sum() / (4000 * 3)) == pytest.approx(sc.frame_level_sd, rel=0.05)
    assert d_sd(Scenario(3, seed_ratio=4.0)) == pytest.approx(np.sqrt(2 * 17) * Scenario(3).frame_level_sd)
    iou = seed_differences(sim, STATS["lumen_iou"])
    assert abs(iou.mean()) < 3 * iou.std() / np.sqrt(iou.size)
    tp, fn = sim.columns["lumen_tp"], sim.columns["lumen_fn"]
    assert (tp >= 0).all() and (fn >= 0).all() and 0.75 < tp.sum() / (tp + fn).sum() < 0.9
