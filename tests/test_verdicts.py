"""Verdict statistics: per-frame table values, the hierarchical paired bootstrap, Holm, verdicts,
row spreads and "indistinguishable from best", each against an explicit reference."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softennet.errors import UserError
from softennet.metrics import IoUAccumulator
from softennet.report import bootstrap
from softennet.report.aggregate import sample_std
from softennet.report.frame_metrics import (LUMEN_IOU, MEAN_IOU, FrameTable, MeanOfFrames, default_metric_stats,
                                            metric_stats, read_frame_table, stack_terms)
from softennet.report.table_stats import rank_column, row_spread, table_statistics
from softennet.report.verdicts import (Comparison, decide, evaluate_comparisons, holm, paired_difference,
                                       seed_tests)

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
    result = paired_difference(better, other, STATS[metric], n_resamples=200)
    expected = sum(_loop_value(better[s], metric) - _loop_value(other[s], metric) for s in (0, 2)) / 2
    assert result.diff == pytest.approx(expected, abs=1e-12, rel=0)
    assert (result.seeds, result.n_seeds, result.n_frames) == ((0, 2), 2, len(FRAMES))
    assert result.ci[0] <= result.diff <= result.ci[1]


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


def test_one_seed_and_identical_rows_give_zero_and_inconclusive():
    row = _row(4, seeds=(0,))
    (result,) = evaluate_comparisons([Comparison("same", "abs_rel", "a", "b")], {"a": row, "b": dict(row)},
                                     n_resamples=500)
    assert (result.diff, result.ci, result.p, result.p_holm) == (0.0, (0.0, 0.0), 1.0, 1.0)
    assert result.verdict == "inconclusive" and result.n_seeds == 1
    assert result.p_ttest is None and result.p_wilcoxon is None


def test_a_clear_difference_is_supported_and_its_reverse_contradicted():
    good, bad = _row(5, depth_shift=-0.1, lumen_gain=30), _row(6)
    comparisons = [Comparison("good beats bad", m, "good", "bad") for m in ("abs_rel", "a1", "lumen_iou")]
    comparisons.append(Comparison("bad beats good", "abs_rel", "bad", "good"))
    results = evaluate_comparisons(comparisons, {"good": good, "bad": bad}, n_resamples=1000)
    assert [r.verdict for r in results] == ["supported", "contradicted", "supported", "contradicted"]
    # a1 is built like abs_rel here, so "good" (shifted down) is worse on a max metric: contradicted
    assert results[0].diff < 0 and results[1].diff < 0 and results[2].diff > 0
    assert results[0].p == pytest.approx(2 / 1001) and results[0].p_holm == pytest.approx(4 * 2 / 1001)
    assert results[3].diff == -results[0].diff and results[3].ci == (-results[0].ci[1], -results[0].ci[0])
    assert all(r.ci[0] <= r.diff <= r.ci[1] for r in results)
    record = results[0].to_dict()
    assert list(record)[:11] == ["name", "metric", "better", "than", "diff", "ci", "p", "p_holm",
                                 "n_seeds", "n_frames", "verdict"]
    assert record["ci"] == list(results[0].ci) and record["direction"] == "min" and record["n_seeds"] == 3
    assert 0 < record["p_ttest"] < 0.05 and record["p_wilcoxon"] is None  # 3 seeds: t-test only


def test_a_ci_containing_zero_is_inconclusive_whatever_the_p():
    assert decide(-0.1, (-0.2, -0.01), 1e-9, "min") == "supported"
    assert decide(-0.1, (-0.2, -0.01), 1e-9, "max") == "contradicted"
    assert decide(-0.1, (-0.2, -0.01), 0.2, "min") == "inconclusive"
    for ci in [(-0.2, 0.05), (0.0, 0.2), (-0.2, 0.0), (math.nan, math.nan)]:
        assert decide(-0.1, ci, 1e-9, "min") == "inconclusive"
        assert decide(0.1, ci, 1e-9, "max") == "inconclusive"
    with pytest.raises(ValueError, match="direction"):
        decide(0.1, (0.05, 0.2), 1e-9, "up")


def test_holm_matches_a_hand_computation():
    # sorted: 0.01*4 = 0.04, 0.03*3 = 0.09, 0.04*2 = 0.08 -> 0.09 (monotone), 0.5*1 = 0.5
    assert holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5], abs=1e-15)
    assert holm([0.3, 0.6]) == pytest.approx([0.6, 0.6]) and holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])
    assert holm([]) == []


def test_the_bootstrap_is_reproducible():
    a, b = _row(7), _row(8)
    comparisons = [Comparison("c", m, "a", "b") for m in ("rmse", "mean_iou")]
    first = evaluate_comparisons(comparisons, {"a": a, "b": b}, n_resamples=700, seed=3)
    again = evaluate_comparisons(comparisons, {"a": a, "b": b}, n_resamples=700, seed=3)
    other_seed = evaluate_comparisons(comparisons, {"a": a, "b": b}, n_resamples=700, seed=4)
    dump = lambda results: json.dumps([r.to_dict() for r in results])  # noqa: E731
    assert dump(first) == dump(again) and dump(first) != dump(other_seed)
    assert first[0].diff == other_seed[0].diff  # only the resampling depends on the seed


def _loop_resample_means(terms, aggregation, n_resamples, seed):
    """Second implementation of the resampling: the same draws, one resample at a time by indexing."""
    rng = np.random.default_rng(seed)
    n_rows, n_seeds, n_frames, _ = terms.shape
    out = []
    for start in range(0, n_resamples, bootstrap.BLOCK):
        size = min(bootstrap.BLOCK, n_resamples - start)
        drawn = rng.integers(0, n_seeds, size=(size, n_seeds))
        picks = rng.integers(0, n_frames, size=(size * n_seeds, n_frames)).reshape(size, n_seeds, n_frames)
        for r in range(size):
            totals = np.array([[terms[i, drawn[r, j]][picks[r, j]].sum(axis=0) for j in range(n_seeds)]
                               for i in range(n_rows)])
            out.append(aggregation.value(totals).mean(axis=1))
    return np.array(out)


@pytest.mark.parametrize("aggregation", [MeanOfFrames("abs_rel"), MEAN_IOU])
def test_the_vectorised_resampling_matches_a_loop(aggregation):
    tables = list(_row(9).values()) + list(_row(10).values())
    terms = stack_terms(tables, aggregation, [str(i) for i in range(6)]).reshape(2, 3, len(FRAMES), -1)
    fast = bootstrap.resample_seed_means(terms, aggregation, 300, seed=11)  # crosses a block boundary
    assert fast.shape == (300, 2)
    np.testing.assert_allclose(fast, _loop_resample_means(terms, aggregation, 300, 11), rtol=0, atol=1e-12)


def test_ci_coverage_and_false_positives_on_a_synthetic_null():
    """Rows with the same distribution (frame difficulty shared, seed and frame noise): the 95% CI
    should hold the true difference 0 about 95% of the time (a rough check, 200 data sets)."""
    rng = np.random.default_rng(123)
    covered = rejected = 0
    for i in range(200):
        frame = rng.normal(0, 1, 40)
        x = frame + rng.normal(0, 0.05, (2, 4, 1)) + rng.normal(0, 0.3, (2, 4, 40))
        draws = bootstrap.resample_seed_means(np.stack([x, np.ones_like(x)], -1), MeanOfFrames("x"), 400, i)
        low, high = bootstrap.percentile_ci(draws[:, 0] - draws[:, 1])
        covered += low <= 0 <= high
        rejected += bootstrap.bootstrap_p(draws[:, 0] - draws[:, 1]) < 0.05
    assert 0.88 <= covered / 200 <= 0.99 and rejected / 200 <= 0.10


def test_bootstrap_p_counts_both_tails_with_the_plus_one_correction():
    assert bootstrap.bootstrap_p(np.array([-1.0, -2.0, 3.0, -0.5])) == pytest.approx(2 * 2 / 5)
    assert bootstrap.bootstrap_p(np.array([1.0, 2.0, np.nan])) == pytest.approx(2 / 3)
    assert bootstrap.bootstrap_p(np.zeros(9)) == 1.0


def test_seed_tests_use_scipy_with_enough_seeds():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 6), rng.normal(1, 1, 6)
    from scipy import stats
    assert seed_tests(a, b) == (pytest.approx(stats.ttest_rel(a, b).pvalue), pytest.approx(stats.wilcoxon(a, b).pvalue))
    assert seed_tests(a[:3], b[:3])[1] is None and seed_tests(a[:2], b[:2]) == (None, None)
    assert seed_tests(np.arange(4.0), np.arange(4.0) + 1) == (None, None)  # every seed differs by the same amount


def test_row_spread_is_mean_std_n_and_a_bootstrap_ci():
    row = _row(12)
    spread = row_spread("r", row, STATS["rmse"], n_resamples=500)
    values = [_loop_value(row[s], "rmse") for s in (0, 1, 2)]
    assert spread.mean == pytest.approx(sum(values) / 3, abs=1e-12)
    assert spread.std == pytest.approx(sample_std(values), abs=1e-12) and spread.n == 3
    assert spread.ci[0] < spread.mean < spread.ci[1]
    single = row_spread("r", {0: row[0]}, STATS["rmse"], n_resamples=500)
    assert (single.std, single.ci, single.n) == (None, None, 1)


@pytest.mark.parametrize("metric", ["abs_rel", "a1"])
def test_rows_the_bootstrap_cannot_tell_from_the_best(metric):
    rng = np.random.default_rng(13)
    best = {s: _table(rng, depth_shift=-0.1 if metric == "abs_rel" else 0.1) for s in range(3)}
    twin = {s: FrameTable(t.frames, {k: v + rng.normal(0, 1e-4, v.shape) for k, v in t.columns.items()})
            for s, t in best.items()}
    runs = {"worse": _row(14), "best": best, "twin": twin, "lone": _row(15, seeds=(7,))}
    ranking = rank_column(runs, STATS[metric], n_resamples=500)
    assert ranking.best in ("best", "twin") and ranking.untested == ("lone",)
    assert ranking.indistinguishable == tuple({"best", "twin"} - {ranking.best})


def test_table_statistics_skip_rows_without_the_metric():
    lumen_only = {s: FrameTable(t.frames, {k: v for k, v in t.columns.items() if k.startswith("lumen_")})
                  for s, t in _row(16).items()}
    runs = {"a": _row(17), "b": _row(18), "lumen": lumen_only}
    spreads, rankings = table_statistics(runs, ["abs_rel", "lumen_iou"], n_resamples=300)
    assert ("lumen", "abs_rel") not in spreads and ("lumen", "lumen_iou") in spreads
    assert rankings["abs_rel"].best in ("a", "b") and rankings["lumen_iou"].metric == "lumen_iou"
    runs["a"][1] = lumen_only[1]
    with pytest.raises(UserError, match=r"row a: seeds \[1\] have no abs_rel"):
        table_statistics(runs, ["abs_rel"], n_resamples=300)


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
        paired_difference(a, short, STATS["abs_rel"], labels=("a", "b"))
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


def test_an_undefined_value_or_no_frames_is_an_error_naming_the_run():
    rng = np.random.default_rng(21)
    no_lumen = _table(rng, where="runs/n/metrics_frames.csv")
    for name in ("lumen_tp", "lumen_fp", "lumen_fn"):
        no_lumen.columns[name][:] = 0
    with pytest.raises(UserError, match="row b, seed 0: lumen_iou is undefined"):
        paired_difference({0: _table(rng)}, {0: no_lumen}, STATS["lumen_iou"], labels=("a", "b"))
    with pytest.raises(UserError, match="row r, seed 0: lumen_iou is undefined"):
        row_spread("r", {0: no_lumen}, STATS["lumen_iou"])
    empty = FrameTable((), {"abs_rel": np.empty(0)}, "e.csv")
    with pytest.raises(UserError, match=r"row r, seed 0 \(e.csv\): no test frames"):
        row_spread("r", {0: empty}, STATS["abs_rel"])
