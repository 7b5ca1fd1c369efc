"""The training-throughput benchmark in quick mode (its own file: it takes minutes; see test_benchmarks.py)."""
import pytest


def test_train_benchmark_runs_in_quick_mode(quick_benchmarks):
    train = quick_benchmarks("train")["benchmarks"]["train"]
    assert {(r["pathway"], r["precision"]) for r in train["rows"]} == {
        (p, q) for p in ("none", "conv", "pac") for q in ("fp32", "bf16")}
    for row in train["rows"]:
        assert row["pairs_per_s"] > 0 and row["gflop_per_pair"] > 0 and 0 < row["fraction_of_peak"]
    # each precision's fraction is against that precision's own measured matmul peak
    assert train["matmul_peak_gflops_fp32"] > 0 and train["matmul_peak_gflops_bf16"] > 0
    row = train["rows"][-1]
    peak = train[f"matmul_peak_gflops_{row['precision']}"]
    # the three figures are each rounded to 3 decimals: that bounds how far the ratio can drift
    assert row["fraction_of_peak"] == pytest.approx(row["achieved_gflops"] / peak, abs=1e-3 + 1e-3 / peak)
