"""PAC cost: the shifted-slice PAC (``softennet.nets.pac.pac_conv2d``) against ``nn.Conv2d`` of the same
shape (k = 3, C -> C, zero padding) and against the naive unfold PAC, forward + backward, at the shape
of each decoder level (where the TFG layers sit) for a 256x256 input, batch 4.

Reported per level: median seconds of one forward+backward (gradients w.r.t. input, guidance and
weights; the conv has no guidance), the ratios pac/conv and unfold/pac (medians of per-round ratios,
the methods interleaved), and the bytes autograd saves for backward (the activation memory each form
holds per layer). ``quick``: 64x64 input, batch 1. The guidance is random with |f_i - f_j|^2 ~ 2.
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


def _once(fn, args, device: str) -> float:
    for a in args:
        a.grad = None
    _sync(device)
    t0 = time.perf_counter()
    out = fn(*args)
    out.backward(torch.ones_like(out))
    _sync(device)
    return time.perf_counter() - t0


def time_interleaved(methods: dict, args, repeats: int, device: str) -> dict[str, list[float]]:
    """Seconds of forward + backward of each method, ``repeats`` times, the methods interleaved in
    each round (after one warm-up round) so that load changes on a shared machine hit all alike."""
    times: dict[str, list[float]] = {name: [] for name in methods}
    for i in range(repeats + 1):
        for name, fn in methods.items():
            dt = _once(fn, args, device)
            if i:
                times[name].append(dt)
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


def run(quick: bool = False, device: str = "cpu", threads: int | None = 1) -> dict:
    """``threads``: torch CPU threads while timing (restored after). One thread by default: on a
    shared, oversubscribed machine the many small parallel ops of PAC wait on descheduled threads,
    which measures the machine's load rather than the layer. None keeps torch's setting."""
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _run(quick, device)
    finally:
        torch.set_num_threads(previous)


def _run(quick: bool, device: str) -> dict:
    size, batch, repeats = (64, 1, 3) if quick else (256, 4, 7)
    from rich.progress import track

    rows = []
    for level in track((0, 1, 2, 3, 4), description="PAC vs conv, per decoder level", transient=True,
                       console=_stderr_console()):
        channels, side = DECODER_CHANNELS[level], size >> level
        args = _inputs(batch, channels, side, device, seed=level)
        ref = _conv(*args)
        row = {"level": level, "shape": f"{batch}x{channels}x{side}x{side}"}
        with torch.no_grad():  # sanity: the two PAC forms agree
            err = (pac_conv2d(*args) - pac_conv2d_unfold(*args)).abs().max().item()
        times = time_interleaved(METHODS, args, repeats, device)
        for name, fn in METHODS.items():
            row[f"{name}_s"] = statistics.median(times[name])
        for name, fn in METHODS.items():
            row[f"{name}_saved_MB"] = saved_bytes(fn, args) / 2**20
        # median of the per-round ratios: robust to load that changes between rounds
        row["pac/conv"] = statistics.median(p / c for p, c in zip(times["pac"], times["conv"]))
        row["unfold/pac"] = statistics.median(u / p for u, p in zip(times["pac_unfold"], times["pac"]))
        row["max_abs_diff_pac_vs_unfold"] = err
        del ref
        rows.append(row)
    total = {name: sum(r[f"{name}_s"] for r in rows) for name in METHODS}
    return {
        "input": f"{size}x{size}, batch {batch}, k=3, C->C per decoder level",
        "device": device,
        "threads": torch.get_num_threads(),
        "rows": rows,
        "pac_over_conv_all_levels": total["pac"] / total["conv"],
        "unfold_over_pac_all_levels": total["pac_unfold"] / total["pac"],
        "pac_over_conv_max": max(r["pac/conv"] for r in rows),
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
