"""Phantom renderer throughput: frames per second of ``softennet.data.phantom``.

Measured for the pinhole and the double-sphere camera at 256x256 (``quick``: 64x64, a few
frames): ``setup_s`` (colon, camera path and texture of one sequence), ``render_fps`` (ray
casting + texture + shading, frames traced in batches as the writer does), ``write_fps`` (the
PNG encoding of frame + depth through OpenImageIO) and ``end_to_end_fps`` (``render_dataset``
of one sequence, everything included), plus ray evaluations per pixel (the tracer's work).
The renderer runs single-threaded by design (see ``render._torch_threads``); ``cpu_count`` says
what the machine had.

The machine may be shared, so every row also carries a reference workload timed in the same run
(``ref_matmul_ms``: one single-threaded 512x512 float32 matmul, best of several) and the render's
CPU time (``render_fps_cpu``: frames per second of this process's CPU time, which excludes time
spent waiting for a core); ``render_ms_per_ref`` = milliseconds per frame / ``ref_matmul_ms`` is
comparable between runs on differently loaded machines.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import torch


def ref_matmul_ms(repeats: int = 15) -> float:
    """Best-of wall time (ms) of one single-threaded 512x512 float32 matmul: the load reference."""
    a = torch.rand(512, 512)
    best = float("inf")
    with _threads(1):
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ a
            best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _threads(n):
    from softennet.data.phantom.render import _torch_threads

    return _torch_threads(n)


def _one(camera: str, size: int, frames: int) -> dict:
    from softennet.data.phantom import PhantomOptions
    from softennet.data.phantom.render import (SequenceRenderer, _torch_threads, frames_per_batch, render_dataset,
                                               write_png)

    opts = PhantomOptions(sequences=1, frames=frames, size=size, camera=camera, seed=11)
    batch = frames_per_batch(size)
    with _torch_threads(1), torch.no_grad():
        t0 = time.perf_counter()
        r = SequenceRenderer(opts, 0)
        setup = time.perf_counter() - t0
        r.render(list(range(min(batch, frames))))  # warm-up
        r.ray_evals = 0
        ref_before = ref_matmul_ms()
        done, t0, c0 = 0, time.perf_counter(), time.process_time()
        out = None
        while done < frames:
            ks = list(range(done, min(done + batch, frames)))
            out = r.render(ks)
            done += len(ks)
        render_s = time.perf_counter() - t0
        render_cpu = time.process_time() - c0
        ref = min(ref_before, ref_matmul_ms())
        evals = r.ray_evals / (frames * size * size)
    tmp = Path(tempfile.mkdtemp(prefix="bench_phantom_"))
    try:
        rgb, codes = out[-1]
        t0 = time.perf_counter()
        for i in range(frames):
            write_png(tmp / f"f{i}.png", rgb)
            write_png(tmp / f"d{i}.png", codes)
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        render_dataset(tmp / "ds", opts, progress=False)
        e2e = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"camera": camera, "size": size, "frames": frames, "batch": batch, "setup_s": setup,
            "render_fps": frames / render_s, "render_fps_cpu": frames / render_cpu, "ref_matmul_ms": ref,
            "render_ms_per_ref": render_s / frames * 1e3 / ref, "write_fps": frames / write_s,
            "end_to_end_fps": frames / e2e, "ray_evals_per_pixel": evals}


def run(quick: bool = False, device: str = "cpu") -> dict:
    """Frames/s of the phantom at 256x256 (quick: 64x64); the renderer is CPU-only (``device`` ignored)."""
    size, frames = (64, 16) if quick else (256, 32)
    rows = [_one(cam, size, frames) for cam in ("pinhole", "double_sphere")]
    for r in rows:
        print(f"phantom {r['camera']:>13} {r['size']}px: render {r['render_fps']:.2f} frames/s "
              f"({r['render_fps_cpu']:.2f} per CPU-second; {r['render_ms_per_ref']:.1f} x a 512^2 matmul of "
              f"{r['ref_matmul_ms']:.2f} ms per frame), end-to-end {r['end_to_end_fps']:.2f} frames/s, "
              f"setup {r['setup_s']:.2f} s, {r['ray_evals_per_pixel']:.1f} ray evaluations/pixel")
    return {"input": f"{size}x{size}, {frames} frames, 1 sequence", "device": "cpu", "threads": 1,
            "cpu_count": os.cpu_count(), "rows": rows,
            "goal_fps_256": 50.0}


if __name__ == "__main__":
    import sys

    run(quick="--quick" in sys.argv)
