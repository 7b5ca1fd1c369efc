"""Every benchmark runs in quick mode through the one runner and writes its JSON and Markdown.

Nothing here asserts a speed: only that each benchmark still works and reports its figures.
"""
import json
import math

from benchmarks.__main__ import discover, main


def _positive_numbers(obj):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        assert math.isfinite(obj) and obj >= 0, obj
    elif isinstance(obj, dict):
        for v in obj.values():
            _positive_numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            _positive_numbers(v)


def test_all_benchmarks_run_in_quick_mode(tmp_path):
    names = discover()
    assert {"pac", "train", "inference", "phantom", "sweep"} <= set(names)
    rc = main(["--quick", "--out", str(tmp_path)])
    results = json.loads((tmp_path / "results.json").read_text())
    failed = {n: r["error"].splitlines()[-1] for n, r in results["benchmarks"].items() if "error" in r}
    assert rc == 0 and not failed, failed
    assert set(results["benchmarks"]) == set(names)
    assert results["machine"]["cpu_count"] >= 1 and "torch" in results["machine"]
    train = results["benchmarks"]["train"]
    assert {r["variant"] for r in train["rows"]} == {"baseline_depth", "simple_pathways", "softennet"}
    for row in train["rows"]:
        assert row["pairs_per_s"] > 0 and row["gflop_per_pair"] > 0 and 0 < row["fraction_of_matmul_peak"]
    _positive_numbers({k: v for k, v in results["benchmarks"].items()})
    md = (tmp_path / "results.md").read_text()
    for name in names:
        assert f"## {name}" in md
