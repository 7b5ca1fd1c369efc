"""The benchmark runner, and the light benchmarks in quick mode through it.

The three that take minutes in quick mode (train, inference, sweep) have a file each
(test_bench_*.py), so that pytest-xdist runs them on separate workers. Nothing here asserts a speed:
only that each benchmark still works and reports its figures.
"""
import pytest

from benchmarks.__main__ import discover

# benchmark -> the test file that runs it in quick mode
QUICK_TESTS = {"pac": "test_benchmarks.py", "phantom": "test_benchmarks.py", "overhead": "test_benchmarks.py",
               "precision": "test_benchmarks.py", "train": "test_bench_train.py",
               "inference": "test_bench_inference.py", "sweep": "test_bench_sweep.py"}
LIGHT = sorted(n for n, f in QUICK_TESTS.items() if f == "test_benchmarks.py")


def test_every_benchmark_has_a_quick_mode_test():
    from pathlib import Path

    assert set(discover()) == set(QUICK_TESTS)
    here = Path(__file__).parent
    assert "quick_benchmarks(*LIGHT)" in (here / "test_benchmarks.py").read_text()
    for name, file in QUICK_TESTS.items():
        if name not in LIGHT:
            assert f'quick_benchmarks("{name}")' in (here / file).read_text(), (name, file)


def test_light_benchmarks_run_in_quick_mode(quick_benchmarks):
    results = quick_benchmarks(*LIGHT)
    assert results["machine"]["cpu_count"] >= 1 and "torch" in results["machine"]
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
    assert results["benchmarks"]["pac"]["rows"] and results["benchmarks"]["phantom"]["rows"]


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
    quick = _plan(quick=True, device="cpu")  # quick: both precisions always, emulated bf16 timed less
    assert [(p, n) for _, _, p, n in quick] == [("fp32", 2), ("bf16", 2 if native else steps)]


def test_merge_keeps_the_other_benchmarks_with_their_own_date_and_machine():
    """--merge: a rerun of some benchmarks replaces only theirs; the others keep what they were
    measured on (one from before ``measured`` existed gets the old file's date and machine)."""
    from benchmarks.__main__ import merged, to_markdown

    old = {"date": "2026-12-13 05:53", "command": "python -m benchmarks", "machine": {"cpu_model": "Intel"},
           "benchmarks": {"pac": {"rows": [{"a": 1}]}, "train": {"rows": [{"b": 2}]}}}
    new = {"date": "2026-12-24 02:00", "command": "python -m benchmarks --only train", "quick": False,
           "machine": {"cpu_model": "AMD EPYC", "cpu_vector_isa": "AVX2"},
           "benchmarks": {"train": {"rows": [{"b": 3}, {"b": 4, "c": 5}],
                                    "measured": {"date": "2026-12-24 02:00", "machine": {"cpu_model": "AMD EPYC"}}}}}
    out = merged(old, new)
    assert list(out["benchmarks"]) == ["pac", "train"] and out["benchmarks"]["train"]["rows"][0] == {"b": 3}
    assert out["benchmarks"]["pac"]["measured"] == {"date": "2026-12-13 05:53", "command": "python -m benchmarks",
                                                    "machine": {"cpu_model": "Intel"}}
    md = to_markdown(out)
    assert "Measured 2026-12-13 05:53 by `python -m benchmarks` on Intel" in md
    assert "| b | c |" in md  # columns: every row's keys
