"""Training-step throughput (pairs/s) per pathway, size, precision and compilation, FLOPs per pair,
and the fraction of this machine's measured peak (of the same precision) that a training step reaches.

The step timed is ``softennet.training.train.Trainer.train_step`` (the real one: both frames through the
networks under the precision's autocast, pose, every loss in float32, backward, Adam) on a batch of
the phantom, for the two-task model with each pathway (``none``: two disconnected networks, ``conv``:
simple pathways, ``pac``: SoftEnNet). Rows: 64x64 (batch 8) and 256x256 (batch 4) on a CPU, in fp32
and bf16; on CUDA 256x256 batch 20 (the paper's) in fp32 and the precision ``auto`` picks there
(bf16, or fp16 with a gradient scaler), with the seconds one paper-scale epoch (12,530 pairs) takes.
Each configuration has an eager row (``compiled`` false, ``train.compile: off``) and a compiled one
(``train.compile: on``), their steps interleaved in one run; the compiled row records the first
compile's seconds with an empty inductor cache and, for ``pac``, a later run's with the cache the
first filled (``compile_speedup_<precision>``: compiled / eager pairs/s). Quick mode times eager rows
only: an inductor compile takes minutes on a small CPU.

The peak of a precision is the best rate of several dense kernels in that dtype
(:func:`measure_peak`): torch's matmul at several sizes and oneDNN (cuDNN) convolutions, 1x1 and 3x3;
``peak_set_by_<precision>`` names the kernel that set it. (A matmul alone is no ceiling: on an AMD
CPU with AVX-512 torch's fp32 matmul ran an AVX2 path while oneDNN's convolutions ran AVX-512, and
training "reached" 102% of it.) FLOPs come from ``torch.utils.flop_counter`` over one training step
(matmuls and convolutions, forward and backward), so the fraction says how much of the step is
dense-math-bound work running at the peak rate; elementwise passes (PAC's kernels, the losses, the
optimiser) count no FLOPs and only take time.

CPU runs use one torch thread by default (what each of the sweep's two workers gets on 2 cores).
On a CPU each row also has ``pairs_per_cpu_s`` and ``fraction_of_peak_cpu``: the same figures timed
by this process's CPU seconds (the peak too), which a shared, busy machine distorts far less than
wall time; on an idle machine the two agree.
"""
from __future__ import annotations

import os
import sys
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


def _best_seconds(fn, device: str, repeats: int, clock) -> float:
    for _ in range(2):
        fn()
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t0 = clock()
        fn()
        _sync(device)
        best = min(best, clock() - t0)
    return max(best, 1e-9)


def matmul_flops(device: str, n: int, dtype: torch.dtype, repeats: int = 10, clock=time.perf_counter) -> float:
    """FLOP/s of torch's n x n matmul in ``dtype`` (the best of ``repeats`` runs), timed by ``clock``
    (``time.process_time``: this process's CPU seconds, the figure a busy shared machine distorts
    least for a one-thread run)."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    return 2 * n**3 / _best_seconds(lambda: a @ b, device, repeats, clock)


def conv_flops(device: str, channels: int, size: int, kernel: int, dtype: torch.dtype, batch: int = 1,
               repeats: int = 10, clock=time.perf_counter) -> float:
    """FLOP/s of a ``channels -> channels`` convolution (``kernel`` x ``kernel``, "same" padding) on a
    (batch, channels, size, size) input in ``dtype``: oneDNN's on a CPU, cuDNN's on CUDA."""
    x = torch.randn(batch, channels, size, size, device=device).to(dtype)
    w = torch.randn(channels, channels, kernel, kernel, device=device).to(dtype)
    run = lambda: torch.nn.functional.conv2d(x, w, padding=kernel // 2)  # noqa: E731
    return 2 * batch * channels**2 * kernel**2 * size**2 / _best_seconds(run, device, repeats, clock)


def peak_kernels(quick: bool, device: str) -> dict:
    """The kernels whose best rate is the peak: {name: ("matmul", n) | ("conv", channels, size, kernel,
    batch)}. Matmuls at several sizes and oneDNN convolutions (1x1, the densest; 3x3 at the encoder's
    widths), since on a CPU the two libraries may use different vector paths (torch's fp32 matmul on
    an AMD CPU ran AVX2 where oneDNN's convolutions ran AVX-512)."""
    if quick:
        shapes = [("matmul", 128), ("matmul", 256), ("conv", 64, 16, 1, 1), ("conv", 64, 16, 3, 1)]
    elif device == "cuda":
        shapes = [("matmul", 4096), ("matmul", 8192), ("conv", 512, 64, 1, 8), ("conv", 256, 64, 3, 8)]
    else:
        shapes = [("matmul", 512), ("matmul", 1024), ("matmul", 2048), ("conv", 256, 64, 1, 1),
                  ("conv", 512, 32, 1, 1), ("conv", 1024, 16, 1, 1), ("conv", 64, 64, 3, 4),
                  ("conv", 256, 16, 3, 4)]
    names = {}
    for shape in shapes:
        if shape[0] == "matmul":
            names[f"matmul {shape[1]}x{shape[1]}"] = shape
        else:
            _, c, size, k, b = shape
            names[f"conv{k}x{k} {c}->{c} {size}x{size} batch {b}"] = shape
    return names


def measure_peak(quick: bool, device: str, dtype: torch.dtype, clock=time.perf_counter) -> dict:
    """``{"flops": best FLOP/s, "set_by": the kernel's name, "kernels_gflops": {name: GFLOP/s}}`` over
    :func:`peak_kernels`: the measured ceiling of dense maths in ``dtype`` on this device."""
    repeats = 3 if quick else 10
    rates = {}
    for name, shape in peak_kernels(quick, device).items():
        if shape[0] == "matmul":
            rates[name] = matmul_flops(device, shape[1], dtype, repeats, clock)
        else:
            rates[name] = conv_flops(device, shape[1], shape[2], shape[3], dtype, shape[4], repeats, clock)
    best = max(rates, key=rates.get)
    return {"flops": rates[best], "set_by": best, "kernels_gflops": {k: round(v / 1e9, 3) for k, v in rates.items()}}


def _trainer(pathway: str, size: int, batch: int, precision: str, device: str, root: Path, compile_mode: str):
    from softennet.config import load_config
    from softennet.training.train import Trainer

    cfg = load_config("cpu", {
        "data.phantom": {"seed": 0, "sequences": 3, "frames": max(8, batch + 4), "size": size},
        "data.height": size, "data.width": size, "data.cache_dir": str(root / "cache"),
        "train.batch_size": batch, "train.precision": precision, "train.compile": compile_mode,
        "device": device, **PATHWAYS[pathway]})
    return Trainer(cfg, root / f"run_{pathway}_{size}_{precision}_{compile_mode}", progress=False)


def step_flops(trainer, batch: dict) -> tuple[float, dict]:
    """FLOPs of one (eager) training step, and the step's losses."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        losses = trainer.train_step(batch)
    return float(counter.get_total_flops()), losses


def timed_step(trainer, batch: dict, device: str) -> tuple[float, float]:
    """(wall, CPU) seconds of one training step. The CPU seconds (this process) of a one-thread CPU
    step estimate its wall time on an idle core."""
    _sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    losses = trainer.train_step(batch)
    _sync(device)
    return time.perf_counter() - t0, time.process_time() - c0, losses


# the dense kernels of a step (convolutions forward and backward, matrix products), by profiler name
DENSE_OPS = frozenset({"aten::mkldnn_convolution", "aten::convolution_backward", "aten::_slow_conv2d_forward",
                       "aten::_slow_conv2d_backward", "aten::cudnn_convolution", "aten::mm", "aten::addmm",
                       "aten::addmm_", "aten::bmm", "aten::baddbmm"})


def dense_share(trainer, batch: dict) -> float:
    """The share of one training step's CPU time (profiler self time, every op) spent in
    :data:`DENSE_OPS`. A compiled step calls the same convolution and matmul kernels (inductor
    leaves them to oneDNN / BLAS): what compiling can shorten is the rest, so ``1 / dense_share`` is
    the ceiling of the compiled step's speedup (every other op free)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        trainer.train_step(batch)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    return sum(e.self_cpu_time_total for e in events if e.key in DENSE_OPS) / total if total > 0 else float("nan")


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2]


EMULATED_BF16_PLAN = ((64, 2), 1)  # (size, batch), steps: bf16 rows where the CPU has no native bf16


def _plan(quick: bool, device: str) -> list[tuple[int, int, str, int]]:
    """(size, batch, precision, timed steps) rows to measure, each compiled and eager.

    On a CPU without native bfloat16 (no ``avx512_bf16``/``amx_bf16``; ``auto`` trains fp32 there)
    bf16 is emulated, about 20x slower than fp32 (measured on an AVX2-only AMD EPYC): the full run
    then times bf16 once, at 64x64 batch 2, to show the cost, instead of spending hours on it; quick
    mode keeps its bf16 rows but times each one step."""
    from softennet.precision import cpu_has_native_bf16, resolve_precision

    steps = 2 if quick else 5
    if device == "cuda":
        auto = resolve_precision("auto", "cuda").name
        sizes = [(64, 4)] if quick else [(256, 20)]
        return [(s, b, p, steps) for s, b in sizes for p in sorted({"fp32", auto}, key=list(DTYPES).index)]
    sizes = [(32, 2)] if quick else [(64, 8), (256, 4)]
    rows = [(s, b, p, steps) for s, b in sizes for p in ("fp32", "bf16")]
    if cpu_has_native_bf16():
        return rows
    (size, batch), emulated_steps = EMULATED_BF16_PLAN
    if quick:  # every row still, the emulated ones timed once (about 5 s a step at 32 px)
        return [(s, b, p, emulated_steps if p == "bf16" else n) for s, b, p, n in rows]
    return [r for r in rows if r[2] == "fp32"] + [(size, batch, "bf16", emulated_steps)]


def _row(trainer, batch_size: int, pathway: str, size: int, flops: float, wall: list, cpu: list,
         device: str, peaks: dict) -> dict:
    sec, cpu_sec = _median(wall), _median(cpu)
    precision = trainer.precision.name
    row = {"pathway": pathway, "size": size, "batch": batch_size, "precision": precision,
           "compiled": trainer.step_fn.choice.enabled,
           "pairs_per_s": round(batch_size / sec, 3), "step_s": round(sec, 4), "step_cpu_s": round(cpu_sec, 4),
           "gflop_per_pair": round(flops / batch_size / 1e9, 3), "achieved_gflops": round(flops / sec / 1e9, 3),
           "fraction_of_peak": round(flops / sec / peaks[precision]["flops"], 3)}
    if device == "cuda":
        row["paper_epoch_s"] = round(PAPER_EPOCH_PAIRS / row["pairs_per_s"], 1)
    else:  # CPU seconds of the one-thread step: what it takes on an idle core, load mostly aside
        row["pairs_per_cpu_s"] = round(batch_size / cpu_sec, 3)
        row["fraction_of_peak_cpu"] = round(flops / cpu_sec / peaks[f"{precision}_cpu"]["flops"], 3)
    return row


def _rel_diff(a: dict, b: dict) -> float:
    """Largest relative difference between two steps' scalar losses."""
    return max(abs(float(a[k]) - float(b[k])) / max(abs(float(a[k])), 1e-12)
               for k in a if torch.is_tensor(a[k]) and a[k].dim() == 0)


def _pair_rows(pathway: str, size: int, batch_size: int, precision: str, steps: int, device: str,
               peaks: dict, root: Path, compiled_too: bool, later_compile: bool,
               flops_known: dict) -> list[dict]:
    """The eager and (``compiled_too``) the compiled row of one configuration, their timed steps
    interleaved (eager, compiled, eager, ...) so that load on a shared machine hits both alike. The
    compiled row also has ``compile_first_s`` (its first step less a steady one: tracing and code
    generation with an empty inductor cache), with ``later_compile`` ``compile_later_s`` (the same
    after ``torch._dynamo.reset()``, a fresh trainer and the cache the first one filled: what a later
    run of the same shapes pays), and ``loss_rel_diff``, the largest relative difference of the first
    compiled step's losses from the eager step's at the same weights and batch. ``flops_known``:
    {(pathway, size, batch): FLOPs per step}, filled and reused: the count depends on the op shapes,
    not the precision, so another precision's row skips the (slow) counted step."""
    trainers = [_trainer(pathway, size, batch_size, precision, device, root, "off")]
    if compiled_too:
        # every row's compile starts afresh, as a run's process does (one process compiles the trainer's
        # step once per shape: past dynamo's recompile limit it would quietly run eager)
        torch._dynamo.reset()
        trainers.append(_trainer(pathway, size, batch_size, precision, device, root, "on"))
    batch = next(iter(torch.utils.data.DataLoader(trainers[0].datasets["train"], batch_size=batch_size)))
    key = (pathway, size, batch_size)
    if key in flops_known:
        flops, eager_losses = flops_known[key], trainers[0].train_step(batch)  # the eager warm-up
    else:  # a real training step, counted: also the eager warm-up
        flops, eager_losses = step_flops(trainers[0], batch)
        flops_known[key] = flops
    if compiled_too:
        first_s, _, compiled_losses = timed_step(trainers[1], batch, device)
    wall, cpu = [[] for _ in trainers], [[] for _ in trainers]
    for _ in range(steps):
        for i, trainer in enumerate(trainers):
            w, c, _ = timed_step(trainer, batch, device)
            wall[i].append(w)
            cpu[i].append(c)
    rows = [_row(t, batch_size, pathway, size, flops, wall[i], cpu[i], device, peaks) for i, t in enumerate(trainers)]
    if device == "cpu":  # the eager step's dense share, and the compiled speedup it leaves room for
        share = dense_share(trainers[0], batch)
        rows[0]["dense_share"] = round(share, 3)
        rows[0]["compile_ceiling"] = round(1.0 / share, 2)
    if compiled_too:
        steady = _median(wall[1])
        rows[1]["compile_first_s"] = round(first_s - steady, 2)
        rows[1]["loss_rel_diff"] = float(f"{_rel_diff(eager_losses, compiled_losses):.3g}")
        if later_compile:
            torch._dynamo.reset()
            again = _trainer(pathway, size, batch_size, precision, device, root, "on")
            rows[1]["compile_later_s"] = round(timed_step(again, batch, device)[0] - steady, 2)
    return rows


def run(quick: bool = False, device: str = "cpu", threads: int | None = 1,
        pathways: tuple[str, ...] = tuple(PATHWAYS), precisions: tuple[str, ...] = tuple(DTYPES),
        sizes: tuple[int, ...] | None = None, compiled: bool = True) -> dict:
    """``threads``: torch CPU threads while measuring (restored after); None keeps torch's setting.
    ``pathways``, ``precisions``, ``sizes``: only these rows of the plan (the runner measures them all);
    ``compiled`` False: eager rows only (quick mode never compiles)."""
    with torch_threads(threads if device == "cpu" else None):
        return _run(quick, device, pathways, precisions, sizes, compiled)


def _peaks(quick: bool, device: str, precisions: list[str]) -> dict:
    peaks = {p: measure_peak(quick, device, DTYPES[p]) for p in precisions}
    if device == "cpu":
        peaks.update({f"{p}_cpu": measure_peak(quick, device, DTYPES[p], clock=time.process_time)
                      for p in precisions})
    return peaks


def _ratios(rows: list[dict], key: str, better, than) -> dict:
    """``{"pathway size": row(better)[key] / row(than)[key]}`` where both rows exist; ``better`` and
    ``than`` pick rows by (precision, compiled)."""
    by = {(r["pathway"], r["size"], r["precision"], r["compiled"]): r[key] for r in rows if key in r}
    return {f"{p} {s}": round(by[(p, s, *better)] / by[(p, s, *than)], 3)
            for (p, s, *_rest) in by if (p, s, *better) in by and (p, s, *than) in by}


def _run(quick: bool, device: str, pathways: tuple[str, ...], only_precisions: tuple[str, ...],
         sizes: tuple[int, ...] | None = None, compiled: bool = True) -> dict:
    from softennet.training.compile import CACHE_ENV

    plan = [row for row in _plan(quick, device) if row[2] in only_precisions and (sizes is None or row[0] in sizes)]
    precisions = sorted({p for _, _, p, _ in plan}, key=list(DTYPES).index)
    peaks = _peaks(quick, device, precisions)
    rows, flops_known = [], {}
    saved_cache = os.environ.get(CACHE_ENV)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ[CACHE_ENV] = str(Path(tmp) / "inductor")  # empty: the first compile is a first run's
        try:
            for size, batch_size, precision, steps in plan:
                for pathway in pathways:
                    # quick mode: eager only (an inductor compile takes minutes on a small CPU)
                    new = _pair_rows(pathway, size, batch_size, precision, steps, device, peaks, Path(tmp),
                                     compiled_too=compiled and not quick, later_compile=pathway == "pac",
                                     flops_known=flops_known)
                    for row in new:  # progress: each row as it is measured (a full run takes long)
                        print(f"bench_train: {row}", file=sys.stderr, flush=True)
                    rows += new
        finally:
            os.environ.pop(CACHE_ENV) if saved_cache is None else os.environ.__setitem__(CACHE_ENV, saved_cache)
    out = {"rows": rows, "device": device, "torch_threads": torch.get_num_threads(),
           **{f"peak_gflops_{p}": round(v["flops"] / 1e9, 3) for p, v in peaks.items()},
           **{f"peak_set_by_{p}": v["set_by"] for p, v in peaks.items()},
           "peak_kernels_gflops": {p: v["kernels_gflops"] for p, v in peaks.items()},
           "best_fraction_of_peak": {p: max(r["fraction_of_peak"] for r in rows if r["precision"] == p)
                                     for p in precisions},
           "goal_fraction_of_peak": 0.4}
    for p in precisions:
        out[f"compile_speedup_{p}"] = _ratios(rows, "pairs_per_s", (p, True), (p, False))
        if device == "cpu":
            out[f"compile_speedup_{p}_cpu"] = _ratios(rows, "pairs_per_cpu_s", (p, True), (p, False))
    if "bf16" in precisions and "fp32" in precisions:
        for key, name in (("pairs_per_s", "bf16_speedup"), ("pairs_per_cpu_s", "bf16_speedup_cpu")):
            ratios = _ratios(rows, key, ("bf16", False), ("fp32", False))
            if ratios:
                out[name] = ratios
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
    ap.add_argument("--pathways", nargs="+", choices=list(PATHWAYS), default=list(PATHWAYS))
    ap.add_argument("--precisions", nargs="+", choices=list(DTYPES), default=list(DTYPES))
    ap.add_argument("--sizes", nargs="+", type=int, help="only these image sizes of the plan")
    ap.add_argument("--eager-only", action="store_true", help="no compiled rows (each takes minutes to compile)")
    args = ap.parse_args()
    print(json.dumps(run(args.quick, args.device, args.threads, tuple(args.pathways), tuple(args.precisions),
                         tuple(args.sizes) if args.sizes else None, compiled=not args.eager_only), indent=1))
