"""Inference latency: SoftEnNet (PAC pathways, random weights) in PyTorch eager, the exported fp32 graph
and its int8 quantization in onnxruntime, and a torchvision ResNet18 eager forward as the reference,
all at batch 1 on the CPU with the same threads, at 64x64 (``cpu`` preset) and 256x256 (``paper``
preset; ``quick``: 64x64 only).

Timing: engines take turns in rounds; in each round each engine gets a pause (idle worker threads of
the previous engine spin for a while), one untimed call and ``calls`` timed ones, and the round's
median is kept. Reported: the median over rounds per engine and the median over rounds of each
within-round ratio (x ResNet18, speed-up over eager), so a machine whose load drifts between rounds
still gives comparable ratios. GFLOPs are counted on the PyTorch model (``torch.utils.flop_counter``:
convolutions and matrix products); the exported graphs compute the same network.

Also reported: the fp32 graph with onnxruntime's idle threads sleeping instead of spinning, the
parity of the fp32 graph on the timed input, onnxruntime's profile of the fp32 graph per network
part (``softennet.deployment.onnx_profile``), and per pathway level two other PAC forms in onnxruntime beside
the exported one (``pac_forms``: DeformConv, and the GEMM alone; ``benchmarks/pac_graphs.py``).
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

SIZES = {64: "cpu", 256: "paper"}


def _gflops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def _engines(size: int, tmp: Path, threads: int, calibration: int) -> tuple[dict, dict]:
    """The four engines as zero-argument calls on one input, and what was measured building them."""
    import torchvision

    from softennet.config import load_config
    from softennet.deployment.export import export_onnx, parity_check
    from softennet.deployment.int8 import quantize_int8
    from softennet.nets.softennet import InferenceModel, SoftEnNet
    from softennet.deployment.onnxrt import make_session

    cfg = load_config(SIZES[size])
    torch.manual_seed(0)
    net = SoftEnNet.from_config(cfg.model)
    net.set_alpha(0.5)  # guidance well away from 0, so PAC is not a plain convolution
    model = InferenceModel(net).eval()
    resnet = torchvision.models.resnet18(weights=None).eval()
    x = np.random.default_rng(1).random((1, 3, size, size), dtype=np.float32)
    xt = torch.from_numpy(x)
    fp32, int8 = tmp / f"model_{size}.onnx", tmp / f"model_{size}_int8.onnx"
    t0 = time.perf_counter()
    export_onnx(model, fp32, size, size)
    info = {"export_s": time.perf_counter() - t0}
    frames = np.random.default_rng(2).random((calibration, 3, size, size), dtype=np.float32)
    t0 = time.perf_counter()
    quantize_int8(fp32, int8, frames)
    info["quantize_s"] = time.perf_counter() - t0
    parity = parity_check(fp32, model, {"timed_input": x})
    info.update(parity_passed=parity["passed"], parity_depth_max_rel_err=parity["overall"]["depth_max_rel_err"],
                parity_lumen_argmax_agreement=parity["overall"]["lumen_argmax_agreement"],
                parameters=int(sum(p.numel() for p in net.parameters())), preset=SIZES[size],
                gflops={"softennet": _gflops(lambda: model(xt)), "resnet18": _gflops(lambda: resnet(xt))})
    sessions = {k: make_session(p, threads) for k, p in (("onnxruntime fp32", fp32), ("onnxruntime int8", int8))}
    # idle intra-op threads sleep instead of spinning (what predict uses beside its decoder and writer)
    sessions["onnxruntime fp32, no spinning"] = make_session(fp32, threads, spinning=False)

    def eager(m):
        def call():
            with torch.no_grad():
                m(xt)
        return call

    engines = {"resnet18 eager": eager(resnet), "torch eager": eager(model),
               **{k: (lambda s=s: s.run(None, {"image": x})) for k, s in sessions.items()}}
    return engines, info


def _time_rounds(engines: dict, rounds: int, calls: int) -> dict[str, list[float]]:
    """Per engine, the median milliseconds of each round (engines take turns within a round)."""
    from softennet.deployment.export import SETTLE_S, median_latency_ms

    per_round: dict[str, list[float]] = {k: [] for k in engines}
    for _ in range(rounds):
        for name, fn in engines.items():
            time.sleep(SETTLE_S)
            per_round[name].append(median_latency_ms(fn, calls, warmup=1)["median_ms"])
    return per_round


def _rows(size: int, per_round: dict[str, list[float]], gflops: dict) -> list[dict]:
    ref, eager = per_round["resnet18 eager"], per_round["torch eager"]
    rows = []
    for name, ms in per_round.items():
        flops = gflops["resnet18" if name.startswith("resnet18") else "softennet"]
        med = statistics.median(ms)
        rows.append({
            "size": f"{size}x{size}", "engine": name, "ms_median": med, "ms_min_round": min(ms),
            "gflops": flops, "gflop_per_s": flops / med * 1e3,
            "x_resnet18": statistics.median(a / b for a, b in zip(ms, ref)),
            "speedup_over_eager": statistics.median(b / a for a, b in zip(ms, eager)),
        })
    return rows


def _pac_forms(size: int, threads: int, calls: int, by_part: dict) -> list[dict]:
    """Per level, PAC as DeformConv and the scatter form's GEMM alone (``benchmarks/pac_graphs.py``),
    beside what the exported graph's pathways of that level took in its profile."""
    from benchmarks.pac_graphs import level_rows
    from softennet.nets.decoders import DECODER_CHANNELS

    rows = level_rows(size, DECODER_CHANNELS, threads, calls)
    for row in rows:
        row["export_form_profile_ms"] = round(by_part.get(f"pathways L{row['level']}", 0.0), 2)
    return rows


def run(quick: bool = False, device: str = "cpu") -> dict:
    from softennet.deployment.onnx_profile import profile_graph
    from softennet.deployment.onnxrt import default_threads

    threads = default_threads()
    torch.set_num_threads(threads)
    sizes = (64,) if quick else (64, 256)
    rounds, calls, calibration = (2, 2, 4) if quick else (7, 3, 16)
    rows, details, checks = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            engines, info = _engines(size, Path(tmp), threads, calibration)
            per_round = _time_rounds(engines, rounds, calls)
            size_rows = _rows(size, per_round, info["gflops"])
            rows += size_rows
            by = {r["engine"]: r for r in size_rows}
            checks[f"fp32_x_resnet18_{size}"] = by["onnxruntime fp32"]["x_resnet18"]
            checks[f"fp32_speedup_over_eager_{size}"] = by["onnxruntime fp32"]["speedup_over_eager"]
            checks[f"int8_speedup_over_fp32_{size}"] = statistics.median(
                a / b for a, b in zip(per_round["onnxruntime fp32"], per_round["onnxruntime int8"]))
            prof = profile_graph(Path(tmp) / f"model_{size}.onnx", runs=3 if quick else 10, threads=threads)
            info["profile_fp32_ms_by_part"] = {k: round(v, 2) for k, v in prof["by_part"].items()}
            info["profile_fp32_ms_by_op"] = {k: round(v, 2) for k, v in list(prof["by_op"].items())[:8]}
            info["pac_forms"] = _pac_forms(size, threads, 3 if quick else 10, prof["by_part"])
            details[f"{size}x{size}"] = info
    return {
        "rows": rows, "checks": checks, "details": details, "threads": threads, "batch": 1,
        "rounds": rounds, "calls_per_round": calls, "device": "cpu", "requested_device": device,
        "targets": "fp32 graph at 256x256 within 4x of ResNet18 (x_resnet18 <= 4); onnxruntime fp32 "
                   ">= 1.3x faster than eager at 64x64 and 256x256",
        "note": "ms_median: median over rounds of each round's median; ratios: median over rounds of the "
                "within-round ratio; random weights, uniform inputs in [0, 1); int8 calibrated on "
                f"{calibration} random frames (accuracy is checked by softennet export, not here)",
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
