"""The training-throughput benchmark in quick mode (its own file: it takes minutes; see test_benchmarks.py)."""
import pytest


def test_train_benchmark_runs_in_quick_mode(quick_benchmarks):
    results = quick_benchmarks("train")
    train = results["benchmarks"]["train"]
    assert {(r["pathway"], r["precision"]) for r in train["rows"]} == {
        (p, q) for p in ("none", "conv", "pac") for q in ("fp32", "bf16")}
    # quick mode times eager rows only (an inductor compile takes minutes on a small CPU)
    assert not any(r["compiled"] for r in train["rows"])
    for row in train["rows"]:
        assert row["pairs_per_s"] > 0 and row["gflop_per_pair"] > 0 and 0 < row["fraction_of_peak"]
        # the peak is the best of matmuls and oneDNN convolutions: no training step exceeds it
        assert row["fraction_of_peak"] <= 1 and row["fraction_of_peak_cpu"] <= 1, row
        # eager CPU rows: the dense kernels' share of the step and the compiled speedup it leaves room for
        assert 0 < row["dense_share"] <= 1 and row["compile_ceiling"] == pytest.approx(1 / row["dense_share"], abs=0.02)
    for precision in ("fp32", "bf16"):
        kernels = train["peak_kernels_gflops"][precision]
        assert any(k.startswith("matmul") for k in kernels) and any(k.startswith("conv1x1") for k in kernels)
        assert train[f"peak_set_by_{precision}"] in kernels
        assert train[f"peak_gflops_{precision}"] == max(kernels.values())
    row = train["rows"][-1]
    peak = train[f"peak_gflops_{row['precision']}"]
    # the three figures are each rounded to 3 decimals: that bounds how far the ratio can drift
    assert row["fraction_of_peak"] == pytest.approx(row["achieved_gflops"] / peak, abs=1e-3 + 1e-3 / peak)
    # the machine's vector width as torch names it, and when the section was measured
    import platform

    if platform.machine() in ("x86_64", "AMD64"):
        assert results["machine"]["cpu_vector_isa"] in ("DEFAULT", "AVX2", "AVX512")
    assert train["measured"]["date"] == results["date"]


def test_dense_share_counts_convolutions_and_matmuls_only():
    import torch

    from benchmarks.bench_train import dense_share

    class OneOpStep:  # a trainer whose training step is the given work
        def __init__(self, work):
            self.work = work

        def train_step(self, batch):
            return self.work()

    # Work large enough (about 0.3 GFLOP each) that the kernels' time dwarfs the dispatcher's and
    # the profiler's own per-op overhead, even on a loaded CI machine (a 1x8x32x32 convolution
    # measured 0.49 there); each is run once before, so oneDNN's primitive setup is not timed.
    a = torch.randn(512, 512)
    image, weight = torch.randn(1, 64, 64, 64), torch.randn(64, 64, 3, 3)
    matmul, conv = (lambda: a @ a), (lambda: torch.nn.functional.conv2d(image, weight))
    matmul(), conv()
    assert dense_share(OneOpStep(matmul), {}) > 0.9
    assert dense_share(OneOpStep(conv), {}) > 0.9
    assert dense_share(OneOpStep(lambda: (a * 2).exp_()), {}) == 0.0
