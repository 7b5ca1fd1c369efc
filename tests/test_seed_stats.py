"""softennet.report.seed_stats against references: closed forms, statsmodels, explicit loops."""
import math

import numpy as np
import pytest
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower
from statsmodels.stats.weightstats import DescrStatsW, ttost_paired

from softennet.report.seed_stats import (TOO_FEW, holm_reject, judge_family, judge_family_detail, judge_from_p,
                                         paired_t, seeds_needed, t_arrays, t_test_power, tost_arrays, tost_p)

D = np.array([0.012, -0.004, 0.021, 0.008, 0.015])


def test_paired_t_closed_form_and_statsmodels():
    r = paired_t(D)
    n, mean, sd = D.size, D.mean(), D.std(ddof=1)
    half = scipy_stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    assert r.n == 5 and r.diff == pytest.approx(mean) and r.sd == pytest.approx(sd)
    assert r.ci == pytest.approx((mean - half, mean + half))
    low, high = DescrStatsW(D).tconfint_mean(alpha=0.05)
    assert r.ci == pytest.approx((low, high))
    t = mean / (sd / math.sqrt(n))
    assert r.p == pytest.approx(2 * scipy_stats.t.sf(abs(t), n - 1))
    assert paired_t(D, level=0.9).ci[1] < r.ci[1]


def test_paired_t_degenerate_inputs():
    one = paired_t([0.3])
    assert one.n == 1 and one.diff == 0.3 and math.isnan(one.p) and math.isnan(one.ci[0]) and math.isnan(one.sd)
    none = paired_t(np.array([]))
    assert none.n == 0 and math.isnan(none.diff)
    same = paired_t([0.2, 0.2, 0.2])
    assert same.ci == (0.2, 0.2) and same.p == 0.0 and same.sd == 0.0
    assert paired_t([0.0, 0.0]).p == 1.0
    with pytest.raises(ValueError, match="1-D"):
        paired_t(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        paired_t([0.1, math.nan, 0.2])


@pytest.mark.parametrize("margin", [0.005, 0.02, 0.05])
def test_tost_matches_statsmodels(margin):
    zeros = np.zeros_like(D)
    expected = ttost_paired(D, zeros, -margin, margin)[0]
    assert tost_p(D, margin) == pytest.approx(expected, rel=1e-9)


def test_tost_is_interval_inclusion():
    """Rejecting at a <=> the (1 - 2a) t interval lies inside (-m, m)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        d = rng.normal(rng.normal(0, 0.01), 0.01, size=rng.integers(3, 9))
        low, high = paired_t(d, level=0.9).ci
        assert (tost_p(d, 0.02) < 0.05) == (low > -0.02 and high < 0.02)
    with pytest.raises(ValueError, match="positive"):
        tost_p(D, 0)
    assert math.isnan(tost_p([0.1], 0.2))


def test_holm_reject_explicit_loop():
    rng = np.random.default_rng(1)
    for _ in range(8):  # statsmodels' multipletests runs gc.collect() on each call (0.1-0.3 s in a test session)
        p = rng.uniform(0, 0.05, size=rng.integers(1, 12))
        order, expected, going = np.argsort(p, kind="stable"), [False] * p.size, True
        for rank, i in enumerate(order):
            going = going and p[i] <= 0.05 / (p.size - rank)
            expected[i] = going
        assert holm_reject(p, 0.05) == expected
    assert holm_reject([], 0.05) == []


def test_judge_family_without_margins_is_holm():
    rng = np.random.default_rng(2)
    diffs = [rng.normal(mu, 0.01, size=6) for mu in (0.0, 0.02, -0.03, 0.001, 0.015)]
    directions = ["min", "max", "max", "min", "max"]
    detail = judge_family_detail(diffs, directions, None)
    p = [paired_t(d).p for d in diffs]
    rejected, adjusted = multipletests(p, alpha=0.05, method="holm")[:2]
    assert [j.p_holm for j in detail] == pytest.approx(list(adjusted))
    for j, d, direction, r in zip(detail, diffs, directions, rejected):
        wins = d.mean() < 0 if direction == "min" else d.mean() > 0
        assert j.verdict == (("supported" if wins else "contradicted") if r else "inconclusive")
    assert "supported" in [j.verdict for j in detail] and "contradicted" in [j.verdict for j in detail]


def test_judge_family_words():
    d_big = np.array([-0.05, -0.04, -0.06, -0.05])  # lower is better: A better
    d_null = np.array([0.001, -0.001, 0.0005, -0.0002])  # well inside 0.01
    d_noisy = np.array([0.05, -0.04, 0.02])
    d_two = np.array([-0.5, -0.6])
    words = judge_family([d_big, -d_big, d_null, d_noisy, d_two], ["min", "min", "min", "max", "min"],
                         [None, None, 0.01, 0.01, 0.01])
    assert words == ["supported", "contradicted", "equivalent", "inconclusive", TOO_FEW]
    detail = judge_family_detail([d_two, d_big], ["min", "min"], 0.01)
    assert math.isnan(detail[0].p_holm) and detail[0].p_tost_holm is None and detail[1].verdict == "supported"
    with pytest.raises(ValueError, match="direction"):
        judge_family([d_big], ["lower"])
    with pytest.raises(ValueError, match="margins"):
        judge_family([d_big], ["min"], [0.1, 0.2])


def test_judge_family_step_down_with_margins_explicit():
    """The constrained step-down: t counts comparisons with an open hypothesis."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        k = int(rng.integers(1, 6))
        diffs = [rng.normal(rng.normal(0, 0.01), 0.01, size=int(rng.integers(3, 7))) for _ in range(k)]
        margins = [0.01 if rng.random() < 0.6 else None for _ in range(k)]
        hyps = [(paired_t(d).p, i, "diff") for i, d in enumerate(diffs)]
        hyps += [(tost_p(d, m), i, "tost") for i, (d, m) in enumerate(zip(diffs, margins)) if m is not None]
        hyps.sort(key=lambda h: h[0])
        rejected, open_hyps = set(), list(hyps)
        while open_hyps:
            p, i, kind = open_hyps[0]
            t = len({h[1] for h in open_hyps})
            if p > 0.05 / t:
                break
            rejected.add((i, kind))
            open_hyps.pop(0)
        words = judge_family(diffs, ["min"] * k, margins)
        for i, (d, word) in enumerate(zip(diffs, words)):
            if (i, "diff") in rejected:
                assert word == ("supported" if d.mean() < 0 else "contradicted")
            elif (i, "tost") in rejected:
                assert word == "equivalent"
            else:
                assert word == "inconclusive"


def test_judge_family_level_holm_and_stop():
    d_reject = np.array([-0.05, -0.04, -0.06, -0.05])
    d_open = np.array([0.05, -0.04, 0.02])
    detail = judge_family_detail([d_reject, d_open, d_open], ["min"] * 3, None, alpha=0.05)
    assert detail[0].level == pytest.approx(0.05 / 3) and detail[1].level == pytest.approx(0.05 / 2)
    assert judge_family_detail([d_open], ["min"], alpha=0.01)[0].level == pytest.approx(0.01)


def test_power_matches_statsmodels_and_simulation():
    for n, es, alpha in [(5, 1.2, 0.05), (10, 0.8, 0.01), (19, 1.0, 0.05 / 15)]:
        assert t_test_power(n, es, alpha) == pytest.approx(
            TTestPower().power(effect_size=es, nobs=n, alpha=alpha, alternative="two-sided"), rel=1e-6)
    rng = np.random.default_rng(0)
    draws = rng.normal(1.0, 1.0, size=(20000, 6))
    t = draws.mean(1) / (draws.std(1, ddof=1) / math.sqrt(6))
    simulated = np.mean(np.abs(t) > scipy_stats.t.ppf(0.975, 5))
    assert t_test_power(6, 1.0, 0.05) == pytest.approx(simulated, abs=0.01)


@pytest.mark.parametrize("effect,sd,alpha", [(1.0, 1.0, 0.05 / 15), (0.01, 0.0065, 0.05), (0.03, 0.032, 0.01),
                                             (2.0, 1.0, 0.05)])
def test_seeds_needed_matches_statsmodels(effect, sd, alpha):
    solved = TTestPower().solve_power(effect_size=effect / sd, alpha=alpha, power=0.8, alternative="two-sided")
    expected = max(3, math.ceil(solved))
    assert seeds_needed(sd, effect, alpha) == expected
    n = seeds_needed(sd, -effect, alpha)
    assert t_test_power(n, effect / sd, alpha) >= 0.8 and (n == 3 or t_test_power(n - 1, effect / sd, alpha) < 0.8)


def test_seeds_needed_cap_and_degenerate():
    assert seeds_needed(1.0, 0.1, 0.05) is None  # needs ~787
    assert seeds_needed(1.0, 0.1, 0.05, cap=1000) == 787
    assert seeds_needed(1.0, 0.0, 0.05) is None and seeds_needed(math.nan, 0.1, 0.05) is None
    assert seeds_needed(0.0, 0.1, 0.05) == 3
    # issue 22's figures: 15 primaries at 10 seeds detect about 1.7 sd, 63 at 3 seeds about 26
    assert seeds_needed(1.0, 1.7, 0.05 / 15) == 10
    assert seeds_needed(1.0, 26.0, 0.05 / 63) == 3 and seeds_needed(1.0, 22.0, 0.05 / 63) == 4
    assert t_test_power(3, 30 / math.sqrt(3), 0.05 / 63) == pytest.approx(0.5107, abs=1e-3)  # scipy's NaN tail


def test_the_vectorised_kernels_match_the_one_data_set_functions():
    rng = np.random.default_rng(8)
    d = rng.normal(0.01, 0.02, size=(40, 5))
    d[3] = 0.25  # zero spread
    d[4] = 0.0
    arrays, tost = t_arrays(d), tost_arrays(d, 0.03)
    for i, row in enumerate(d):
        one = paired_t(row)
        assert (arrays["diff"][i], arrays["low"][i], arrays["high"][i], arrays["p"][i], arrays["sd"][i]) == \
            pytest.approx((one.diff, *one.ci, one.p, one.sd), rel=1e-12, abs=1e-15)
        assert tost[i] == pytest.approx(tost_p(row, 0.03), rel=1e-12, abs=1e-15)
        if i > 4:
            assert one.p == pytest.approx(scipy_stats.ttest_1samp(row, 0).pvalue, rel=1e-12)
    assert t_arrays(d[:, :1])["p"].shape == (40,) and np.isnan(t_arrays(d[:, :1])["low"]).all()
    assert tost_arrays(d, np.full(40, 0.03)).shape == (40,)


def test_judge_from_p_checks_its_inputs():
    with pytest.raises(ValueError, match="expected 2 values"):
        judge_from_p([0.1, 0.2], [0.0], [None, None], ["min", "min"], [3, 3])
    words = [j.verdict for j in judge_from_p([0.001, 0.5], [-1.0, 1.0], [None, 0.001], ["min", "max"], [3, 3])]
    assert words == ["supported", "equivalent"]
