"""PAC cost: ``softennet.nets.pac.pac_conv2d`` against ``nn.Conv2d`` of the same shape (k = 3, C -> C,
zero padding), forward + backward, at the shape of each decoder level (where the TFG layers sit).

Two inputs: the phantom training shape (64x64, batch 8) and the paper's (256x256, batch 4); two
precisions: float32, and bfloat16 under ``torch.autocast("cpu")`` around both layers (float32 leaves,
as when autocast wraps a network); 1 and 2 torch threads. Per row: median milliseconds of one
forward + backward (gradients w.r.t. input, guidance, weight and bias; the conv has no guidance), and
pac/conv, the median of the per-round ratios (the two interleaved in each round, so that load
changes on a shared machine hit both alike; at least 7 rounds and 0.25 s of each), and pac/conv_best,
the ratio of the fastest rounds. The float32, 1-thread rows also time the naive unfold
PAC and give the bytes autograd saves for backward. ``kernel`` says whether the fused CPU kernel ran
and the seconds this process spent building or loading it (paid once per machine / per process).
``quick``: 64x64 input, batch 1, 1 thread. The guidance is random with |f_i - f_j|^2 ~ 2.
"""
from __future__ import annotations

import statistics
import time

import torch
import torch.nn.functional as F

from softennet.nets.decoders import DECODER_CHANNELS
from softennet.nets.pac import pac_conv2d, pac_conv2d_unfold


def _conv(x, g, w, b):
    return F.conv2d(x, w, b, padding=w.shape[-1] // 2)


METHODS = {"conv": _conv, "pac": pac_conv2d, "pac_unfold": pac_conv2d_unfold}
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}


def _inputs(batch: int, channels: int, size: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, channels, size, size, generator=g).to(device).requires_grad_()
    # guidance scaled so that |f_i - f_j|^2 ~ 2 on average: kernels ~ exp(-1), neither ~1 nor ~0
    f = (torch.randn(batch, channels, size, size, generator=g) / channels**0.5).to(device).requires_grad_()
    w = (0.1 * torch.randn(channels, channels, 3, 3, generator=g)).to(device).requires_grad_()
    b = torch.zeros(channels).to(device).requires_grad_()
    return x, f, w, b


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _once(fn, args, device: str, dtype: torch.dtype | None = None) -> float:
    for a in args:
        a.grad = None
    _sync(device)
    t0 = time.perf_counter()
    with torch.autocast(device, dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        out = fn(*args)
    out.float().backward(torch.ones(out.shape, device=out.device))
    _sync(device)
    return time.perf_counter() - t0


def time_interleaved(methods: dict, args, repeats: int, device: str, dtype: torch.dtype | None = None,
                     min_seconds: float = 0.0, max_repeats: int = 60) -> dict[str, list[float]]:
    """Seconds of forward + backward of each method, the methods interleaved in each round (after one
    warm-up round) so that load changes on a shared machine hit all alike: ``repeats`` rounds, more
    (up to ``max_repeats``) until every method has run ``min_seconds`` in all.
    ``dtype``: autocast dtype around each call (None: no autocast)."""
    times: dict[str, list[float]] = {name: [] for name in methods}
    i = 0
    while i <= repeats or (i <= max_repeats and min(sum(t) for t in times.values()) < min_seconds):
        for name, fn in methods.items():
            dt = _once(fn, args, device, dtype)
            if i:
                times[name].append(dt)
        i += 1
    return times


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def saved_bytes(fn, args) -> int:
    """Bytes of the tensors autograd saves for backward in one forward of ``fn(*args)``."""
    total = 0

    def pack(t):
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn(*args)
    return total


def _kernel_status(device: str) -> dict:
    from softennet.nets import pac_cpu

    if device != "cpu":
        return {"fused_cpu_kernel": False}
    t0 = time.perf_counter()
    ok = pac_cpu.kernel() is not None
    return {"fused_cpu_kernel": ok, "build_or_load_s": round(time.perf_counter() - t0, 2)}


def _row(level: int, batch: int, size: int, precision: str, threads: int, repeats: int, device: str) -> dict:
    channels, side = DECODER_CHANNELS[level], size >> level
    args = _inputs(batch, channels, side, device, seed=level)
    full = precision == "fp32" and threads == 1  # the reference rows: also the unfold PAC and memory
    methods = METHODS if full else {k: METHODS[k] for k in ("conv", "pac")}
    times = time_interleaved(methods, args, repeats, device, PRECISIONS[precision], min_seconds=0.25)
    row = {"input": f"{size}x{size} b{batch}", "precision": precision, "threads": threads, "level": level,
           "shape": f"{batch}x{channels}x{side}x{side}"}
    for name in methods:
        row[f"{name}_ms"] = 1e3 * statistics.median(times[name])
    # median of the per-round ratios: robust to load that changes between rounds; and the ratio of the
    # fastest rounds (load only ever adds time)
    row["pac/conv"] = statistics.median(p / c for p, c in zip(times["pac"], times["conv"]))
    row["pac/conv_best"] = min(times["pac"]) / min(times["conv"])
    row["rounds"] = len(times["pac"])
    if full:
        row["unfold/pac"] = statistics.median(u / p for u, p in zip(times["pac_unfold"], times["pac"]))
        for name in methods:
            row[f"{name}_saved_MB"] = saved_bytes(methods[name], args) / 2**20
        with torch.no_grad():  # sanity: the two PAC forms agree
            row["max_abs_diff_pac_vs_unfold"] = (pac_conv2d(*args) - pac_conv2d_unfold(*args)).abs().max().item()
    return row


def run(quick: bool = False, device: str = "cpu", threads: tuple[int, ...] | None = None) -> dict:
    """``threads``: the torch CPU thread counts to time (restored after); default (1, 2), quick (1,)."""
    from rich.progress import track

    inputs = [(64, 1)] if quick else [(64, 8), (256, 4)]
    repeats = 3 if quick else 7
    threads = threads or ((1,) if quick else (1, 2))
    configs = [(size, batch, prec, n, level) for size, batch in inputs for prec in PRECISIONS for n in threads
               for level in range(len(DECODER_CHANNELS))]
    previous = torch.get_num_threads()
    status = _kernel_status(device)
    rows = []
    try:
        for size, batch, prec, n, level in track(configs, description="PAC vs conv, per decoder level",
                                                 transient=True, console=_stderr_console()):
            torch.set_num_threads(n)
            rows.append(_row(level, batch, size, prec, n, repeats, device))
    finally:
        torch.set_num_threads(previous)
    worst = {}
    for r in rows:
        key = f"{r['input']} {r['precision']} {r['threads']} thread(s)"
        worst[key] = max(worst.get(key, 0.0), r["pac/conv"])
    return {"inputs": ", ".join(f"{s}x{s} batch {b}" for s, b in inputs) + ", k=3, C->C per decoder level",
            "device": device, "kernel": status, "rows": rows, "pac_over_conv_max": worst}


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
