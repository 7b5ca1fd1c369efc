"""One reduction rule: the registry's ``reduce`` turns per-frame values into the split value for
evaluation, the report's per-run table value and the ONNX graph check alike."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from softennet.metric_registry import LUMEN_COUNTS, METRICS
from softennet.evaluation.metrics import FrameValues, IoUAccumulator
from softennet.evaluation.reductions import class_ious, split_value
from softennet.report.frame_metrics import FrameTable, NotAdditive, default_metric_stats

ABS_REL = [0.30, 0.10, None, 0.20, 0.90]  # frame 2 has no depth ground truth
COUNTS = {"lumen_tp": [5, 0, 3, 7, 1], "lumen_fp": [1, 2, 0, 0, 4], "lumen_fn": [0, 3, 1, 2, 0],
          "lumen_tn": [20, 30, 25, 10, 5]}


def _frames() -> FrameValues:
    values = FrameValues()
    values.add({"abs_rel": ABS_REL, "scale": [1.0, 1.2, None, 0.8, 1.5], **COUNTS}, range(5))
    return values


def _table(values: FrameValues) -> FrameTable:
    """The per-frame table a run's metrics_frames.csv holds for these frames (NaN: no value)."""
    columns = {name: np.array([math.nan if v is None else v for v in column], dtype=np.float64)
               for name, column in values.columns.items()}
    return FrameTable(tuple(("S", i) for i in range(len(values))), columns)


def test_split_value_follows_reduce_against_references():
    present = np.array([v for v in ABS_REL if v is not None])
    columns = {"abs_rel": ABS_REL, "scale": [1.0, 1.2, math.nan, 0.8, 1.5], **COUNTS}
    assert split_value(METRICS["abs_rel"], columns) == float(np.mean(present))
    ratios = np.array([1.0, 1.2, 0.8, 1.5])
    assert split_value(METRICS["scale_median"], columns) == float(np.median(ratios))
    # Monodepth2's spread, written out: sqrt(mean((r/m - mean(r/m))^2)) with m the median
    scaled = ratios / np.median(ratios)
    assert split_value(METRICS["scale_std"], columns) == pytest.approx(
        math.sqrt(sum((x - scaled.mean()) ** 2 for x in scaled) / len(scaled)), rel=1e-12)
    reference = IoUAccumulator()  # the confusion matrix over all frames, [gt, pred]
    reference.add_confusion([[[tn, fp], [fn, tp]] for tp, fp, fn, tn in zip(*(COUNTS[n] for n in LUMEN_COUNTS))])
    assert split_value(METRICS["lumen_iou"], columns) == reference.compute()["lumen_iou"] == 16 / (16 + 7 + 6)
    assert split_value(METRICS["mean_iou"], columns) == reference.compute()["mean_iou"]
    assert split_value(METRICS["rmse"], columns) is None  # no column
    assert split_value(METRICS["abs_rel"], {"abs_rel": [None, math.nan]}) is None  # no frame with a value
    assert np.isnan(class_ious(0, 0, 0, 4)[1]) and class_ious(0, 0, 0, 4)[0] == 1.0  # a class that never occurs


def test_a_median_metric_is_a_median_in_evaluation_in_the_report_and_in_the_graph_check(monkeypatch):
    from softennet.deployment.graph_eval import _Tally

    median = float(np.median([v for v in ABS_REL if v is not None]))
    mean = float(np.mean([v for v in ABS_REL if v is not None]))
    assert median != pytest.approx(mean)
    monkeypatch.setitem(METRICS, "abs_rel", replace(METRICS["abs_rel"], reduce="median"))
    values = _frames()
    assert values.summary()["abs_rel"] == median  # evaluation (metrics.json)
    stat = default_metric_stats()["abs_rel"]
    assert stat.table_value(_table(values)) == median  # the report's per-run value
    assert isinstance(stat.aggregation, NotAdditive)  # and no mean-based interval or verdict
    tally = _Tally()
    tally.columns["abs_rel"] = [v for v in ABS_REL if v is not None]
    tally.columns["rmse"] = [1.0] * 4
    assert tally.result()["abs_rel"] == median  # the ONNX graph check
    monkeypatch.undo()
    assert _frames().summary()["abs_rel"] == mean


def test_the_report_value_is_the_evaluation_value_for_every_metric():
    values = _frames()
    summary = values.summary()
    table = _table(values)
    for name, stat in default_metric_stats().items():
        if name in summary:
            assert stat.table_value(table) == summary[name], name
            # the additive terms the bootstrap resamples give the same value over all frames
            total = stat.aggregation.value(stat.aggregation.terms(table).sum(axis=0))
            assert float(total) == pytest.approx(summary[name], rel=1e-12), name


def test_graph_check_counts_lumen_pixels_as_evaluation_does():
    from softennet.deployment.graph_eval import _Tally

    rng = np.random.default_rng(3)
    tally, reference = _Tally(), IoUAccumulator(ignore_index=-1)
    for _ in range(3):
        prob = rng.random((2, 8, 8))
        labels = rng.integers(-1, 2, size=(8, 8))
        tally.add_lumen(prob, labels)
        reference.update(prob.argmax(0), labels)
    got = tally.result()
    assert got["lumen_iou"] == reference.compute()["lumen_iou"]
