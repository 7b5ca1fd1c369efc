"""The sweep-harness benchmark in quick mode (its own file: it starts several CLI processes and takes
minutes; see test_benchmarks.py)."""


def test_sweep_benchmark_runs_in_quick_mode(quick_benchmarks):
    sweep = quick_benchmarks("sweep")["benchmarks"]["sweep"]
    whats = [r["what"] for r in sweep["rows"]]
    assert whats[0] == "one variant: softennet train (wall)" and len(whats) == 6
    assert "2 variants: sweep run --workers 2 (wall)" in whats  # quick: two variants
    assert all(r["best_s"] > 0 for r in sweep["rows"])
    assert sweep["workers2_speedup"] > 0 and sweep["wall_ratio_sweep_over_train"] > 0
    assert sweep["config"].startswith("quick")
