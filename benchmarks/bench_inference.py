"""Inference latency: the full SoftEnNet (PAC pathways, random weights) in PyTorch eager versus the same
network exported to ONNX and run by onnxruntime, batch 1 at 256x256 (``quick``: 64x64), on the CPU
(the export path targets CPU inference; onnxruntime here has only the CPU provider).

Reported: median / min / max milliseconds per frame of each engine (same thread count), fps, the
speed-up onnxruntime / eager, the export time, and the parity of the exported graph on the timed input.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def run(quick: bool = False, device: str = "cpu") -> dict:
    from softennet.config import load_config
    from softennet.export import export_onnx, measure_latency, parity_check, random_inputs
    from softennet.nets.build import InferenceModel, build_model

    size, repeats, warmup = (64, 5, 2) if quick else (256, 20, 3)
    cfg = load_config("cpu")
    torch.manual_seed(0)
    net = build_model(cfg.model)
    net.set_alpha(0.5)
    model = InferenceModel(net).eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        t0 = time.perf_counter()
        export_onnx(model, path, size, size)
        export_s = time.perf_counter() - t0
        parity = parity_check(path, model, random_inputs(size, size, batches=(1,)))
        lat = measure_latency(path, model, size, size, repeats=repeats, warmup=warmup)
        size_mb = path.stat().st_size / 2**20
    t_eager, t_ort = lat["torch_eager"], lat["onnxruntime"]
    return {
        "input": f"1x3x{size}x{size}",
        "device": "cpu",
        "requested_device": device,
        "threads": lat["threads"],
        "repeats": repeats,
        "torch_eager_median_ms": t_eager["median_ms"],
        "torch_eager_min_ms": t_eager["min_ms"],
        "onnxruntime_median_ms": t_ort["median_ms"],
        "onnxruntime_min_ms": t_ort["min_ms"],
        "torch_eager_fps": 1e3 / t_eager["median_ms"],
        "onnxruntime_fps": 1e3 / t_ort["median_ms"],
        "speedup_ort_over_eager": lat["speedup"],
        "export_s": export_s,
        "onnx_MB": size_mb,
        "parity_depth_max_rel_err": parity["overall"]["depth_max_rel_err"],
        "parity_lumen_argmax_agreement": parity["overall"]["lumen_argmax_agreement"],
        "parity_passed": parity["passed"],
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "note": "median of repeated batch-1 runs after warm-up; np.random inputs in [0, 1)",
        "numpy": np.__version__,
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
