"""The metric registry: the one place names and directions live, and everything that ranks reads it."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest
import yaml

from softennet.config import ConfigError, load_config
from softennet.metric_registry import (DIRECTIONS, FRAME_COLUMNS, GROUPS, METRICS, MetricError, get_metric,
                                       known_names, resolve_mode)
from softennet.report.aggregate import RunResult, aggregate_table
from softennet.sweep.select import select_winner, selection_rule
from softennet.sweep.spec import SweepError, load_sweep
from softennet.sweep.store import RunStore

PACKAGE = Path(__file__).resolve().parent.parent / "softennet"


def test_every_metric_is_complete():
    for m in METRICS.values():
        assert m.group in GROUPS and m.direction in (*DIRECTIONS, None), m
        assert m.text and m.latex and m.description, m
        assert all(c in FRAME_COLUMNS for c in m.of), m
    assert {m.group for m in METRICS.values()} == set(GROUPS)
    assert METRICS["abs_rel"].direction == "min" and METRICS["a1"].direction == "max"
    assert METRICS["lumen_iou"].direction == "max" and METRICS["photometric"].direction == "min"
    assert METRICS["scale_median"].direction is None and METRICS["photometric_identity"].direction is None
    assert METRICS["rmse"].format(0.123456) == "0.1235" and METRICS["rmse"].format(float("nan")) == "nan"


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(MetricError, match=r"select: unknown metric 'psnr': expected one of abs_rel, sq_rel, .*"
                                          r"lumen_iou, mean_iou, photometric, .*scale_std$"):
        get_metric("psnr", where="select")
    assert known_names(("last",)).endswith("scale_std, last")
    with pytest.raises(MetricError, match="mode 'up': expected min or max"):
        resolve_mode("rmse", "up")
    with pytest.raises(MetricError, match="scale_std has no direction .*give --mode, min or max"):
        resolve_mode("scale_std", mode_key="--mode")
    assert resolve_mode("scale_std", "min") == "min" and resolve_mode("a2") == "max"


def test_direction_drives_the_report_ranking():
    for m in METRICS.values():
        runs = [RunResult("lo", "Lo", 0, "lo0", "done", {m.name: 0.1}),
                RunResult("hi", "Hi", 0, "hi0", "done", {m.name: 0.2})]
        table = aggregate_table("t", runs, [m.name])
        marks = {row.label: row.cells[m.name].mark for row in table.rows}
        expected = {"min": {"lo": "best", "hi": "second"}, "max": {"lo": "second", "hi": "best"},
                    None: {"lo": None, "hi": None}}[m.direction]
        assert marks == expected, m.name
        assert table.columns[0].direction == m.direction


def test_config_mode_follows_the_metric_unless_given():
    assert load_config("cpu", {"eval.best_metric": "lumen_iou"}).eval.best_mode == "max"
    assert load_config("cpu", {"eval.best_metric": "rmse"}).eval.best_mode == "min"
    assert load_config("cpu", {"eval.best_metric": "a1", "eval.best_mode": "min"}).eval.best_mode == "min"
    assert load_config("cpu").eval.best_mode == "min"  # "last": unused, but the run ids stay as they were
    lumen_only = load_config("cpu", {"eval.best_metric": "photometric", "model.tasks": ["lumen"],
                                     "model.pathway": "none"})
    assert (lumen_only.eval.best_metric, lumen_only.eval.best_mode) == ("lumen_iou", "max")
    with pytest.raises(ConfigError, match=r"eval\.best_metric: .*unknown metric 'iou': expected one of abs_rel.*last"):
        load_config("cpu", {"eval.best_metric": "iou"})
    with pytest.raises(ConfigError, match=r"best_metric: scale_median has no direction .*give best_mode"):
        load_config("cpu", {"eval.best_metric": "scale_median"})


def _sweep(tmp_path, select):
    path = tmp_path / "w.yaml"
    path.write_text(yaml.safe_dump({"name": "w", "base": "cpu", "select": select,
                                    "variants": [{"label": "a"}, {"label": "b", "overrides": {"loss.w_depth": 0.5}}]}))
    return load_sweep(path)


def test_selection_mode_follows_the_metric_unless_given(tmp_path):
    spec = _sweep(tmp_path, {"metric": "a1"})
    assert (spec.select.metric, spec.select.mode) == ("a1", "max")
    store = RunStore(tmp_path / "runs")
    for v, a1, rmse in zip(spec.variants, (0.6, 0.8), (1.0, 2.0)):
        d = store.run_dir(v.id)
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"a1": a1, "rmse": rmse}))
    assert select_winner([spec], store)[0].label == "b"  # a1: higher is better
    assert select_winner([spec], store, metric="rmse")[0].label == "a"  # rmse alone: lower is better
    assert select_winner([spec], store, metric="rmse", mode="max")[0].label == "b"
    assert selection_rule([spec], mode="min") == ("a1", "min")
    with pytest.raises(SweepError, match="select: metric: scale_std has no direction"):
        selection_rule([spec], metric="scale_std")
    with pytest.raises(SweepError, match="select: metric: unknown metric 'iou': expected one of abs_rel"):
        selection_rule([spec], metric="iou")


def test_metric_names_are_spelled_in_at_most_two_modules():
    """A metric's name is spelled in the registry and at most one more module (evaluation, which
    computes them). ``photometric`` is left out: it is also a group and the training loss term."""
    names = set(METRICS) - set(GROUPS)
    modules: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in names:
                modules.setdefault(node.value, set()).add(rel)
    assert all("metric_registry.py" in where for where in modules.values())
    too_many = {name: sorted(where) for name, where in modules.items() if len(where) > 2}
    assert not too_many
