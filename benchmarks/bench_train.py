"""Training-step throughput (pairs/s) per pathway, size and precision, FLOPs per pair, and the
fraction of this machine's measured matmul peak (of the same precision) that a training step reaches.

The step timed is ``softennet.train.Trainer.train_step`` (the real one: both frames through the
networks under the precision's autocast, pose, every loss in float32, backward, Adam) on a batch of
the phantom, for the two-task model with each pathway (``none``: two disconnected networks, ``conv``:
simple pathways, ``pac``: SoftEnNet). Rows: 64x64 (batch 8) and 256x256 (batch 4) on a CPU, in fp32
and bf16; on CUDA 256x256 batch 20 (the paper's) in fp32 and the precision ``auto`` picks there
(bf16, or fp16 with a gradient scaler), with the seconds one paper-scale epoch (12,530 pairs) takes.

The peak of a precision is the best time of an n x n matmul in that dtype (:func:`matmul_peak_flops`),
measured the same way for each. FLOPs come from ``torch.utils.flop_counter`` over one training step
(matmuls and convolutions, forward and backward), so the fraction says how much of the step is
dense-math-bound work running at the matmul rate; elementwise passes (PAC's kernels, the losses,
the optimiser) count no FLOPs and only take time.

CPU runs use one torch thread by default (what each of the sweep's two workers gets on 2 cores).
On a CPU each row also has ``pairs_per_cpu_s`` and ``fraction_of_peak_cpu``: the same figures timed
by this process's CPU seconds (the peak too), which a shared, busy machine distorts far less than
wall time; on an idle machine the two agree.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from benchmarks.threads import torch_threads

PATHWAYS = {
    "none": {"model.pathway": "none"},
    "conv": {"model.pathway": "conv"},
    "pac": {"model.pathway": "pac"},
}
PAPER_EPOCH_PAIRS = 12530
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def matmul_peak_flops(device: str, n: int = 1024, repeats: int = 10, dtype: torch.dtype = torch.float32,
                      clock=time.perf_counter) -> float:
    """Matmul FLOP/s in ``dtype`` measured here (the best of ``repeats`` runs of an n x n product),
    timed by ``clock`` (``time.process_time``: this process's CPU seconds, the figure a busy shared
    machine distorts least for a one-thread run)."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t0 = clock()
        a @ b
        _sync(device)
        best = min(best, clock() - t0)
    return 2 * n**3 / max(best, 1e-9)


def _trainer(pathway: str, size: int, batch: int, precision: str, device: str, root: Path):
    from softennet.config import load_config
    from softennet.train import Trainer

    cfg = load_config("cpu", {
        "data.phantom": {"seed": 0, "sequences": 3, "frames": max(8, batch + 4), "size": size},
        "data.height": size, "data.width": size, "data.cache_dir": str(root / "cache"),
        "train.batch_size": batch, "train.precision": precision, "device": device, **PATHWAYS[pathway]})
    return Trainer(cfg, root / f"run_{pathway}_{size}_{precision}", progress=False)


def step_flops(trainer, batch: dict) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        trainer.train_step(batch)
    return float(counter.get_total_flops())


def time_steps(trainer, batch: dict, steps: int, device: str, warm_up: bool = True) -> tuple[float, float]:
    """Median (wall, CPU) seconds per training step over ``steps`` steps (after one warm-up step, unless
    the caller has just run one: ``warm_up=False``). The CPU seconds (this process) of a one-thread
    CPU step estimate its wall time on an idle core."""
    if warm_up:
        trainer.train_step(batch)
    times, cpu = [], []
    for _ in range(steps):
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        trainer.train_step(batch)
        _sync(device)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return sorted(times)[len(times) // 2], sorted(cpu)[len(cpu) // 2]


EMULATED_BF16_PLAN = ((64, 2), 1)  # (size, batch), steps: bf16 rows where the CPU has no native bf16


def _plan(quick: bool, device: str) -> list[tuple[int, int, str, int]]:
    """(size, batch, precision, timed steps) rows to measure.

    On a CPU without native bfloat16 (no ``avx512_bf16``/``amx_bf16``; ``auto`` trains fp32 there)
    bf16 is emulated, about 20x slower than fp32 (measured on an AVX2-only AMD EPYC): the full run
    then times bf16 once, at 64x64 batch 2, to show the cost, instead of spending hours on it."""
    from softennet.precision import cpu_has_native_bf16, resolve_precision

    steps = 2 if quick else 5
    if device == "cuda":
        auto = resolve_precision("auto", "cuda").name
        sizes = [(64, 4)] if quick else [(256, 20)]
        return [(s, b, p, steps) for s, b in sizes for p in sorted({"fp32", auto}, key=list(DTYPES).index)]
    sizes = [(32, 2)] if quick else [(64, 8), (256, 4)]
    rows = [(s, b, p, steps) for s, b in sizes for p in ("fp32", "bf16")]
    if quick or cpu_has_native_bf16():
        return rows
    (size, batch), emulated_steps = EMULATED_BF16_PLAN
    return [r for r in rows if r[2] == "fp32"] + [(size, batch, "bf16", emulated_steps)]


def _row(trainer, batch: dict, pathway: str, size: int, precision: str, steps: int, device: str,
         peaks: dict) -> dict:
    batch_size = batch["target"].shape[0]
    flops = step_flops(trainer, batch)  # a real training step: it is also the warm-up
    sec, cpu_sec = time_steps(trainer, batch, steps, device, warm_up=False)
    row = {"pathway": pathway, "size": size, "batch": batch_size, "precision": trainer.precision.name,
           "pairs_per_s": round(batch_size / sec, 3), "step_s": round(sec, 4), "step_cpu_s": round(cpu_sec, 4),
           "gflop_per_pair": round(flops / batch_size / 1e9, 3), "achieved_gflops": round(flops / sec / 1e9, 3),
           "fraction_of_peak": round(flops / sec / peaks[trainer.precision.name], 3)}
    if device == "cuda":
        row["paper_epoch_s"] = round(PAPER_EPOCH_PAIRS / row["pairs_per_s"], 1)
    else:  # CPU seconds of the one-thread step: what it takes on an idle core, load mostly aside
        row["pairs_per_cpu_s"] = round(batch_size / cpu_sec, 3)
        row["fraction_of_peak_cpu"] = round(flops / cpu_sec / peaks[f"{trainer.precision.name}_cpu"], 3)
    return row


def run(quick: bool = False, device: str = "cpu", threads: int | None = 1) -> dict:
    """``threads``: torch CPU threads while measuring (restored after); None keeps torch's setting."""
    with torch_threads(threads if device == "cpu" else None):
        return _run(quick, device)


def _run(quick: bool, device: str) -> dict:
    plan = _plan(quick, device)
    precisions = sorted({p for _, _, p, _ in plan}, key=list(DTYPES).index)
    n = 256 if quick else (4096 if device == "cuda" else 1024)
    peaks = {p: matmul_peak_flops(device, n=n, dtype=DTYPES[p]) for p in precisions}
    if device == "cpu":
        peaks.update({f"{p}_cpu": matmul_peak_flops(device, n=n, dtype=DTYPES[p], clock=time.process_time)
                      for p in precisions})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size, batch_size, precision, steps in plan:
            for pathway in PATHWAYS:
                trainer = _trainer(pathway, size, batch_size, precision, device, Path(tmp))
                loader = torch.utils.data.DataLoader(trainer.datasets["train"], batch_size=batch_size)
                rows.append(_row(trainer, next(iter(loader)), pathway, size, precision, steps, device, peaks))
    out = {"rows": rows, "device": device, "torch_threads": torch.get_num_threads(),
           **{f"matmul_peak_gflops_{p}": round(v / 1e9, 3) for p, v in peaks.items()},
           "best_fraction_of_peak": {p: max(r["fraction_of_peak"] for r in rows if r["precision"] == p)
                                     for p in precisions},
           "goal_fraction_of_peak": 0.4}
    if "bf16" in precisions and "fp32" in precisions:
        for key, name in (("pairs_per_s", "bf16_speedup"), ("pairs_per_cpu_s", "bf16_speedup_cpu")):
            by = {(r["pathway"], r["size"], r["precision"]): r[key] for r in rows if key in r}
            if by:
                out[name] = {f"{p} {s}": round(by[(p, s, "bf16")] / by[(p, s, "fp32")], 3)
                             for (p, s, prec) in by if prec == "fp32" and (p, s, "bf16") in by}
    if device == "cuda":
        out["gpu"] = torch.cuda.get_device_name(0)
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_train", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    print(json.dumps(run(args.quick, args.device, args.threads), indent=1))
