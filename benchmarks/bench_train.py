"""Training-step throughput (pairs/s) of the paper's variants, FLOPs per pair, and the fraction of this
machine's measured matmul peak that a training step achieves.

The step timed is ``softennet.train.Trainer.train_step`` (the real one: both frames through the
networks, pose, every loss, backward, Adam) on batches of the phantom.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

VARIANTS = {
    "baseline_depth": {"model.tasks": ["depth"], "model.pathway": "none"},
    "simple_pathways": {"model.pathway": "conv"},
    "softennet": {"model.pathway": "pac"},
}


def matmul_peak_flops(device: str, n: int = 1024, repeats: int = 10) -> float:
    """Float32 matmul FLOP/s measured here (the best of several runs of an n x n product)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        a @ b
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def _trainer(size: int, batch: int, overrides: dict, device: str, root: Path):
    from softennet.config import load_config
    from softennet.train import Trainer

    cfg = load_config("cpu", {
        "data.phantom": {"seed": 0, "sequences": 3, "frames": max(8, batch + 4), "size": size},
        "data.height": size, "data.width": size, "data.cache_dir": str(root / "cache"),
        "train.batch_size": batch, "device": device, **overrides})
    return Trainer(cfg, root / "run", progress=False)


def step_flops(trainer, batch: dict) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        trainer.train_step(batch)
    return float(counter.get_total_flops())


def time_steps(trainer, batch: dict, steps: int, device: str) -> float:
    """Median seconds per training step over ``steps`` steps (after one warm-up step)."""
    trainer.train_step(batch)
    times = []
    for _ in range(steps):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        trainer.train_step(batch)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def run(quick: bool = False, device: str = "cpu") -> dict:
    sizes = [(32, 2)] if quick else ([(64, 8), (256, 4)] if device == "cpu" else [(256, 20)])
    steps = 2 if quick else 5
    peak = matmul_peak_flops(device, n=256 if quick else 1024)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size, batch_size in sizes:
            for name, overrides in VARIANTS.items():
                trainer = _trainer(size, batch_size, overrides, device, Path(tmp) / f"{name}_{size}")
                loader = torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=batch_size)
                batch = next(iter(loader))
                flops = step_flops(trainer, batch)
                sec = time_steps(trainer, batch, steps, device)
                rows.append({"variant": name, "size": size, "batch": batch_size,
                             "pairs_per_s": round(batch_size / sec, 3), "step_s": round(sec, 4),
                             "gflop_per_pair": round(flops / batch_size / 1e9, 3),
                             "achieved_gflops": round(flops / sec / 1e9, 2),
                             "fraction_of_matmul_peak": round(flops / sec / peak, 3)})
    out = {"rows": rows, "matmul_peak_gflops": round(peak / 1e9, 2), "device": device,
           "torch_threads": torch.get_num_threads()}
    if device == "cuda" and not quick:
        sm = next(r for r in rows if r["variant"] == "softennet")
        out["seconds_per_epoch_12530_pairs"] = round(12530 / sm["pairs_per_s"], 1)
    return out
