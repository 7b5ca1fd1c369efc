"""Verdict statistics: per-frame table values, per-seed paired differences, the seed-level t
interval and test, Holm over the primary comparisons, verdicts, seeds needed, row spreads and
"indistinguishable from best", each against an explicit reference."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softennet.errors import UserError
from softennet.evaluation.metrics import IoUAccumulator
from softennet.report.aggregate import sample_std
from softennet.report.frame_metrics import (LUMEN_IOU, MEAN_IOU, FrameTable, MeanOfFrames, default_metric_stats,
                                            metric_stats, read_frame_table)
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests

from softennet.report.seed_stats import seeds_needed
from softennet.report.table_stats import rank_column, row_spread, table_statistics
from softennet.report.verdicts import Comparison, evaluate_comparisons, per_seed_differences, pooled_sd

DEPTH = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
STATS = default_metric_stats()
FRAMES = tuple((f"S{s}", i) for s in (7, 8) for i in range(12))


def _table(rng, depth_shift=0.0, lumen_gain=0, frames=FRAMES, where="run"):
    """A run's per-frame metrics: depth columns around 0.2 + depth_shift, and the confusion counts
    of a 10x10 lumen map per frame whose prediction gets ``lumen_gain`` more pixels right."""
    n = len(frames)
    columns = {name: np.abs(rng.normal(0.2 + depth_shift, 0.05, n)) for name in DEPTH}
    lumen = rng.integers(20, 60, n).astype(float)
    tp = np.minimum(lumen, rng.integers(5, 20, n) + lumen_gain)
    fp = rng.integers(0, 10, n).astype(float)
    columns.update(lumen_tp=tp, lumen_fn=lumen - tp, lumen_fp=fp, lumen_tn=100 - lumen - fp)
    return FrameTable(tuple(frames), columns, where)


def _row(seed, seeds=(0, 1, 2), **kwargs):
    rng = np.random.default_rng(seed)
    return {s: _table(rng, where=f"row{seed}/seed{s}", **kwargs) for s in seeds}


def _loop_value(table, metric):
    """The table value by explicit loops over the frames (the reference)."""
    i = {key: n for n, key in enumerate(table.frames)}
    rows = [{name: float(col[i[key]]) for name, col in table.columns.items()} for key in sorted(i)]
    if metric in DEPTH:
        values = [r[metric] for r in rows if not math.isnan(r[metric])]
        return sum(values) / len(values)
    tp = fp = fn = tn = 0.0
    for r in rows:
        tp, fp, fn, tn = tp + r["lumen_tp"], fp + r["lumen_fp"], fn + r["lumen_fn"], tn + r["lumen_tn"]
    lumen, wall = tp / (tp + fp + fn), tn / (tn + fp + fn)
    return lumen if metric == "lumen_iou" else (lumen + wall) / 2


@pytest.mark.parametrize("metric", ["abs_rel", "a1", "lumen_iou", "mean_iou"])
def test_diff_matches_an_explicit_loop_over_shared_seeds(metric):
    better, other = _row(1, seeds=(0, 1, 2)), _row(2, seeds=(0, 2, 5))
    better[0].columns["abs_rel"][[3, 9]] = np.nan  # frames without depth are left out of the mean
    shuffled = np.random.default_rng(0).permutation(len(FRAMES))  # other rows list frames in another order
    other = {s: FrameTable(tuple(t.frames[j] for j in shuffled), {k: v[shuffled] for k, v in t.columns.items()})
             for s, t in other.items()}
    result = per_seed_differences(better, other, STATS[metric])
    expected = [_loop_value(better[s], metric) - _loop_value(other[s], metric) for s in (0, 2)]
    np.testing.assert_allclose(result.values, expected, rtol=0, atol=1e-12)
    assert (result.seeds, result.n_frames) == ((0, 2), len(FRAMES))


def test_iou_from_counts_matches_the_accumulator_over_label_maps():
    rng = np.random.default_rng(3)
    gts, preds = rng.integers(0, 2, (9, 8, 8)), rng.integers(0, 2, (9, 8, 8))
    preds[4] = gts[4]  # one perfect frame
    counts = {"lumen_tp": [], "lumen_fp": [], "lumen_fn": [], "lumen_tn": []}
    for p, g in zip(preds, gts):
        for key, (gv, pv) in {"lumen_tp": (1, 1), "lumen_fp": (0, 1), "lumen_fn": (1, 0), "lumen_tn": (0, 0)}.items():
            counts[key].append(float(((g == gv) & (p == pv)).sum()))
    table = FrameTable(tuple(("S1", i) for i in range(9)), {k: np.array(v) for k, v in counts.items()})
    accumulator = IoUAccumulator()
    accumulator.update(preds, gts)
    direct = accumulator.compute()
    assert STATS["lumen_iou"].table_value(table) == pytest.approx(direct["lumen_iou"], abs=1e-15)
    assert STATS["mean_iou"].table_value(table) == pytest.approx(direct["mean_iou"], abs=1e-15)
    # and it is not the mean of the per-frame IoUs
    per_frame = LUMEN_IOU.value(LUMEN_IOU.terms(table))
    assert abs(per_frame.mean() - direct["lumen_iou"]) > 1e-3


def test_an_iou_with_no_pixel_of_a_class_is_left_out_of_the_mean_iou():
    no_wall = np.array([[5.0, 5.0, 0.0, 0.0]])  # totals: lumen tp, tp+fp+fn; wall tn, tn+fp+fn
    assert MEAN_IOU.value(no_wall)[0] == 1.0
    assert math.isnan(MEAN_IOU.value(np.zeros((1, 4)))[0])


def _primary(metric, better="a", than="b", margin=None, name="c"):
    return Comparison(name, metric, better, than, True, margin)


def test_one_seed_and_identical_rows_give_too_few_seeds():
    row = _row(4, seeds=(0,))
    (result,) = evaluate_comparisons([_primary("abs_rel")], {"a": row, "b": dict(row)})
    assert result.diff == 0.0 and result.ci == (None, None) and result.p is None and result.p_holm is None
    assert result.verdict == "too few seeds" and result.n_seeds == 1 and result.seeds_needed is None
    two = _row(4, seeds=(0, 1))
    (result,) = evaluate_comparisons([_primary("abs_rel", margin=0.5)], {"a": two, "b": _row(5, seeds=(0, 1))})
    assert result.verdict == "too few seeds" and result.ci[0] < result.diff < result.ci[1]  # 2 seeds: interval, no verdict


def _loop_t(d):
    """t interval and p by hand (closed form)."""
    n, mean = len(d), sum(d) / len(d)
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    half = scipy_stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    return mean, (mean - half, mean + half), 2 * scipy_stats.t.sf(abs(mean) / (sd / math.sqrt(n)), n - 1), sd


def test_a_clear_difference_is_supported_and_its_reverse_contradicted():
    good, bad = _row(5, depth_shift=-0.1, lumen_gain=30), _row(6)
    comparisons = [_primary(m, "good", "bad", name="good beats bad") for m in ("abs_rel", "a1", "lumen_iou")]
    comparisons.append(_primary("abs_rel", "bad", "good", name="bad beats good"))
    results = evaluate_comparisons(comparisons, {"good": good, "bad": bad})
    assert [r.verdict for r in results] == ["supported", "contradicted", "supported", "contradicted"]
    # a1 is built like abs_rel here, so "good" (shifted down) is worse on a max metric: contradicted
    assert results[0].diff < 0 and results[1].diff < 0 and results[2].diff > 0
    for r, c in zip(results, comparisons):
        d = [_loop_value((good if c.better == "good" else bad)[s], c.metric)
             - _loop_value((bad if c.better == "good" else good)[s], c.metric) for s in (0, 1, 2)]
        mean, ci, p, sd = _loop_t(d)
        assert r.per_seed == pytest.approx(d, abs=1e-12) and r.diff == pytest.approx(mean, abs=1e-12)
        assert r.ci == pytest.approx(ci, abs=1e-12) and r.p == pytest.approx(p, rel=1e-9) and r.sd == pytest.approx(sd)
    holm = multipletests([r.p for r in results], method="holm")[1]
    assert [r.p_holm for r in results] == pytest.approx(list(holm))
    assert results[3].diff == -results[0].diff and results[3].ci == pytest.approx((-results[0].ci[1], -results[0].ci[0]))
    record = results[0].to_dict()
    assert list(record)[:19] == ["name", "metric", "primary", "better", "than", "direction", "diff", "ci", "p",
                                 "p_holm", "margin", "p_tost", "verdict", "n_seeds", "seeds", "per_seed",
                                 "seeds_needed", "sd", "sd_pooled"]
    assert record["ci"] == list(results[0].ci) and record["direction"] == "min" and record["n_seeds"] == 3
    assert record["seeds"] == [0, 1, 2] and record["seeds_needed"] is None  # decided: no seeds needed
    json.dumps(record, allow_nan=False)


def test_secondary_comparisons_have_no_verdict_and_leave_holm_alone():
    good, bad = _row(5, depth_shift=-0.1, lumen_gain=30), _row(6)
    runs = {"good": good, "bad": bad}
    primary = _primary("abs_rel", "good", "bad")
    alone = evaluate_comparisons([primary], runs)[0]
    with_secondary = evaluate_comparisons([primary] + [Comparison("c", m, "good", "bad", False, None)
                                                       for m in ("rmse", "a1", "lumen_iou")], runs)
    assert with_secondary[0].p_holm == alone.p_holm and with_secondary[0].verdict == "supported"
    for r in with_secondary[1:]:
        assert (r.primary, r.verdict, r.p_holm, r.seeds_needed, r.level) == (False, None, None, None, None)
        assert r.ci[0] < r.diff < r.ci[1] and r.p is not None


def test_equivalence_within_a_margin_and_seeds_needed_when_inconclusive():
    rng = np.random.default_rng(30)
    base = _row(31, seeds=range(6))
    close = {s: FrameTable(t.frames, {k: (v + rng.normal(0, 1e-4, v.shape) if not k.startswith("lumen_") else v)
                                      for k, v in t.columns.items()}) for s, t in base.items()}
    runs = {"a": close, "b": base, "c": _row(32, seeds=range(6))}
    results = evaluate_comparisons([_primary("abs_rel", "a", "b", margin=0.01),
                                    _primary("abs_rel", "a", "c", margin=0.01),
                                    _primary("rmse", "a", "c")], runs)
    assert results[0].verdict == "equivalent" and results[0].p_tost < 0.01
    inconclusive = [r for r in results if r.verdict == "inconclusive"]
    assert inconclusive, [r.verdict for r in results]
    for r in inconclusive:
        same_metric = [np.array(x.per_seed) for x in results if x.metric == r.metric]
        assert r.sd_pooled == pytest.approx(pooled_sd(same_metric))
        effect = r.margin if r.margin is not None else r.diff
        assert r.seeds_needed == seeds_needed(r.sd_pooled, effect, r.level)
        # the equivalent comparison's difference hypothesis is still open: three comparisons count
        assert r.level == pytest.approx(0.05 / 3)


def test_pooled_sd_is_the_df_weighted_variance():
    a, b = np.array([1.0, 2.0, 4.0]), np.array([0.0, 1.0])
    expected = math.sqrt((np.var(a, ddof=1) * 2 + np.var(b, ddof=1) * 1) / 3)
    assert pooled_sd([a, b, np.array([5.0])]) == pytest.approx(expected) and pooled_sd([np.array([1.0])]) is None


def test_the_family_level_alpha_is_passed_through():
    a, b = _row(7), _row(8, depth_shift=-0.02)
    loose = evaluate_comparisons([_primary("rmse")], {"a": a, "b": b}, alpha=0.5)[0]
    strict = evaluate_comparisons([_primary("rmse")], {"a": a, "b": b}, alpha=1e-6)[0]
    assert loose.p == strict.p and loose.level == 0.5 and strict.level == 1e-6
    assert strict.verdict == "inconclusive" and (loose.verdict != "inconclusive") == (loose.p <= 0.5)


def test_row_spread_is_mean_std_n_and_a_t_interval():
    row = _row(12)
    spread = row_spread("r", row, STATS["rmse"])
    values = [_loop_value(row[s], "rmse") for s in (0, 1, 2)]
    assert spread.mean == pytest.approx(sum(values) / 3, abs=1e-12)
    assert spread.std == pytest.approx(sample_std(values), abs=1e-12) and spread.n == 3
    assert spread.ci == pytest.approx(_loop_t(values)[1], abs=1e-12)
    single = row_spread("r", {0: row[0]}, STATS["rmse"])
    assert (single.std, single.ci, single.n) == (None, None, 1)


@pytest.mark.parametrize("metric", ["abs_rel", "a1"])
def test_rows_the_seeds_cannot_tell_from_the_best(metric):
    rng = np.random.default_rng(13)
    best = {s: _table(rng, depth_shift=-0.1 if metric == "abs_rel" else 0.1) for s in range(3)}
    twin = {s: FrameTable(t.frames, {k: v + rng.normal(0, 1e-4, v.shape) for k, v in t.columns.items()})
            for s, t in best.items()}
    one_shared = {0: _table(rng), 9: _table(rng)}  # one seed in common with the best: no interval, cannot tell
    runs = {"worse": _row(14), "best": best, "twin": twin, "lone": _row(15, seeds=(7,)), "one": one_shared}
    ranking = rank_column(runs, STATS[metric])
    assert ranking.best in ("best", "twin") and ranking.untested == ("lone",)
    assert ranking.indistinguishable == tuple(sorted({"best", "twin"} - {ranking.best})) + ("one",)


def test_table_statistics_skip_rows_without_the_metric():
    lumen_only = {s: FrameTable(t.frames, {k: v for k, v in t.columns.items() if k.startswith("lumen_")})
                  for s, t in _row(16).items()}
    runs = {"a": _row(17), "b": _row(18), "lumen": lumen_only}
    spreads, rankings = table_statistics(runs, ["abs_rel", "lumen_iou"])
    assert ("lumen", "abs_rel") not in spreads and ("lumen", "lumen_iou") in spreads
    assert rankings["abs_rel"].best in ("a", "b") and rankings["lumen_iou"].metric == "lumen_iou"
    runs["a"][1] = lumen_only[1]
    with pytest.raises(UserError, match=r"row a: seeds \[1\] have no abs_rel"):
        table_statistics(runs, ["abs_rel"])


def test_bad_input_names_what_is_wrong(tmp_path):
    a, b = _row(19), _row(20, seeds=(5,))
    with pytest.raises(UserError, match="share no seed"):
        evaluate_comparisons([Comparison("c", "abs_rel", "a", "b")], {"a": a, "b": b})
    with pytest.raises(UserError, match="no runs of row 'x'"):
        evaluate_comparisons([Comparison("c", "abs_rel", "a", "x")], {"a": a, "b": b})
    with pytest.raises(UserError, match="metric 'scale_median' cannot be compared"):
        evaluate_comparisons([Comparison("c", "scale_median", "a", "b")], {"a": a, "b": b})
    short = {0: _table(np.random.default_rng(0), frames=FRAMES[:-1], where="runs/x/metrics_frames.csv")}
    expected = r"row b, seed 0 \(runs/x/metrics_frames.csv\).*1 missing, 0 extra \(e.g. S8/11\)"
    with pytest.raises(UserError, match=expected):
        per_seed_differences(a, short, STATS["abs_rel"], labels=("a", "b"))
    with pytest.raises(UserError, match="frame listed twice: S1/0"):
        FrameTable((("S1", 0), ("S1", 0)), {})
    bad = _table(np.random.default_rng(0), where="t.csv")
    bad.columns["lumen_fp"][2] = 1.5
    with pytest.raises(UserError, match=r"t.csv: column 'lumen_fp', frame S7/2: 1.5 is not a pixel count"):
        STATS["lumen_iou"].table_value(bad)


def test_read_frame_table_from_csv(tmp_path):
    path = tmp_path / "metrics_frames.csv"
    path.write_text("sequence,index,abs_rel,lumen_tp,lumen_fp,lumen_fn,lumen_tn\n"
                    "S3,0,0.25,4,1,1,10\nS3,1,,2,0,2,12\nS4,0,0.15,0,0,0,16\n")
    table = read_frame_table(path)
    assert table.frames == (("S3", 0), ("S3", 1), ("S4", 0)) and table.where == str(path)
    assert STATS["abs_rel"].table_value(table) == pytest.approx(0.2)
    assert STATS["lumen_iou"].table_value(table) == pytest.approx(6 / 10)
    path.write_text("sequence,index,abs_rel\nS3,zero,0.2\n")
    with pytest.raises(UserError, match="row 1: index 'zero' is not an integer"):
        read_frame_table(path)
    with pytest.raises(UserError, match="cannot read"):
        read_frame_table(tmp_path / "absent.csv")


def test_the_metric_table_comes_from_registry_entries():
    from dataclasses import replace

    from softennet.metric_registry import METRICS

    entries = [METRICS[name] for name in ("abs_rel", "mean_iou", "photometric", "scale_std")]
    stats = metric_stats(entries)
    assert sorted(stats) == ["abs_rel", "mean_iou", "photometric"] and stats["mean_iou"].aggregation is MEAN_IOU
    assert stats["photometric"].aggregation == MeanOfFrames("photometric")
    assert {k: v.direction for k, v in STATS.items() if k in ("rmse", "a3", "lumen_iou")} == \
        {"rmse": "min", "a3": "max", "lumen_iou": "max"}
    # the rule follows the registry's reduce, not the group: a median is no ratio of sums
    median = replace(METRICS["abs_rel"], name="abs_rel_median", reduce="median")
    stat = metric_stats([median])["abs_rel_median"]
    table = FrameTable((("S", 0), ("S", 1), ("S", 2)), {"abs_rel": np.array([0.1, 0.2, 0.6])})
    assert stat.table_value(table) == pytest.approx(0.2)
    with pytest.raises(UserError, match="'abs_rel_median' is reduced by median over frames, which is not a ratio"):
        stat.aggregation.value(stat.aggregation.terms(table).sum(0))
    with pytest.raises(UserError, match="direction 'up'; expected min or max"):
        metric_stats([replace(median, direction="up")])


def test_a_median_metric_is_compared_on_each_runs_median():
    """A reduction with no additive form still gets its verdict: d_s is the difference of the two
    runs' medians over their frames (the table value), checked against numpy and a paired t-test."""
    from dataclasses import replace

    from softennet.metric_registry import METRICS

    stat = metric_stats([replace(METRICS["abs_rel"], name="abs_rel_median", reduce="median")])["abs_rel_median"]
    better, than = _row(3, seeds=(0, 1, 2, 3)), _row(4, seeds=(0, 1, 2, 3), depth_shift=0.05)
    d = per_seed_differences(better, than, stat).values
    expected = [np.median(better[s].columns["abs_rel"]) - np.median(than[s].columns["abs_rel"]) for s in range(4)]
    np.testing.assert_allclose(d, expected, rtol=0, atol=1e-12)
    comparison = Comparison("median", "abs_rel_median", "better", "than")
    (result,) = evaluate_comparisons([comparison], {"better": better, "than": than}, {"abs_rel_median": stat})
    assert result.p == pytest.approx(scipy_stats.ttest_1samp(expected, 0.0).pvalue, rel=1e-9)
    assert result.verdict == "supported" and result.n_seeds == 4  # lower is better: 0.05 lower by construction


def test_an_undefined_value_or_no_frames_is_an_error_naming_the_run():
    rng = np.random.default_rng(21)
    no_lumen = _table(rng, where="runs/n/metrics_frames.csv")
    for name in ("lumen_tp", "lumen_fp", "lumen_fn"):
        no_lumen.columns[name][:] = 0
    with pytest.raises(UserError, match="row b, seed 0: lumen_iou is undefined"):
        per_seed_differences({0: _table(rng)}, {0: no_lumen}, STATS["lumen_iou"], labels=("a", "b"))
    with pytest.raises(UserError, match="row r, seed 0: lumen_iou is undefined"):
        row_spread("r", {0: no_lumen}, STATS["lumen_iou"])
    empty = FrameTable((), {"abs_rel": np.empty(0)}, "e.csv")
    with pytest.raises(UserError, match=r"row r, seed 0 \(e.csv\): no test frames"):
        row_spread("r", {0: empty}, STATS["abs_rel"])
