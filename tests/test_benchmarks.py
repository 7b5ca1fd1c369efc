"""Every benchmark runs in quick mode through the one runner and writes its JSON and Markdown.

Nothing here asserts a speed: only that each benchmark still works and reports its figures.
"""
import json
import math

import pytest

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
    assert {"pac", "train", "inference", "phantom", "sweep", "overhead", "precision"} <= set(names)
    rc = main(["--quick", "--out", str(tmp_path)])
    results = json.loads((tmp_path / "results.json").read_text())
    failed = {n: r["error"].splitlines()[-1] for n, r in results["benchmarks"].items() if "error" in r}
    assert rc == 0 and not failed, failed
    assert set(results["benchmarks"]) == set(names)
    assert results["machine"]["cpu_count"] >= 1 and "torch" in results["machine"]
    train = results["benchmarks"]["train"]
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
    overhead = results["benchmarks"]["overhead"]
    phases = {r["phase"]: r for r in overhead["rows"]}
    assert set(phases) == {"startup", "setup", "train_steps", "data", "val_eval", "test_eval", "checkpoints",
                           "tensorboard", "other"}
    assert phases["train_steps"]["calls"] == overhead["steps"] == 4 and phases["val_eval"]["calls"] == 2
    assert phases["test_eval"]["calls"] == 1 and phases["test_eval"]["seconds"] > 0
    assert sum(r["share"] for r in overhead["rows"]) == pytest.approx(1.0, abs=0.01)
    # a finished cpu-preset run (best_metric last) keeps its weights once: last.pt refers to best.pt
    assert overhead["checkpoint_MB"]["last.pt"] < 0.1 < overhead["checkpoint_MB"]["best.pt"]
    precision = results["benchmarks"]["precision"]
    assert [r["precision"] for r in precision["rows"]] == ["fp32", "bf16"] and precision["speedup"] > 0
    _positive_numbers({k: v for k, v in results["benchmarks"].items()})
    md = (tmp_path / "results.md").read_text()
    for name in names:
        assert f"## {name}" in md


@pytest.mark.parametrize("native", [True, False])
def test_train_plan_times_emulated_bf16_once(monkeypatch, native):
    """Without native bf16 (emulated, ~20x slower than fp32) the full train benchmark times bf16 once,
    small; with it, every size in both precisions."""
    import softennet.precision
    from benchmarks.bench_train import EMULATED_BF16_PLAN, _plan

    monkeypatch.setattr(softennet.precision, "cpu_has_native_bf16", lambda features=None: native)
    plan = _plan(quick=False, device="cpu")
    fp32 = [(s, b) for s, b, p, _ in plan if p == "fp32"]
    bf16 = [(s, b, n) for s, b, p, n in plan if p == "bf16"]
    assert fp32 == [(64, 8), (256, 4)]
    (size, batch), steps = EMULATED_BF16_PLAN
    assert bf16 == ([(64, 8, 5), (256, 4, 5)] if native else [(size, batch, steps)])
    assert {p for _, _, p, _ in _plan(quick=True, device="cpu")} == {"fp32", "bf16"}  # quick: always both
