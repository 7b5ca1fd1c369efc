"""Sweep harness overhead and parallel speed-up, measured with the real commands.

1. Overhead: one variant through ``softennet sweep run`` (local executor, one worker: a forkserver
   worker process, the lease and its heartbeat, status files, progress files, the scheduler's poll)
   against ``softennet train`` on the same configuration; both are fresh processes, timed wall-clock
   from launch to exit, alternated and repeated, the best of each kept. Overhead =
   (sweep - train) / train.
2. Speed-up: four small variants with ``--workers 1`` and with ``--workers 2`` (each worker then gets
   half the CPU threads), each into a fresh store. Speed-up = wall(1) / wall(2).

An untimed warm-up run renders the phantom into a shared cache first, so rendering is not counted.
"""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

TINY_BASE = {
    "extends": "cpu",
    "data": {"dataset": "phantom", "phantom": {"seed": 0, "sequences": 3, "frames": 16, "size": 32},
             "height": 32, "width": 32, "max_eval_frames": 8},
    "train": {"epochs": 1, "batch_size": 2, "max_steps_per_epoch": 4, "checkpoint_every_steps": 4},
    "device": "cpu",
}
FULL_BASE = {
    "extends": "cpu",
    "data": {"dataset": "phantom", "phantom": {"seed": 0, "sequences": 4, "frames": 24, "size": 64},
             "height": 64, "width": 64, "max_eval_frames": 16},
    "train": {"epochs": 2, "batch_size": 4, "max_steps_per_epoch": 12, "checkpoint_every_steps": 12},
    "device": "cpu",
}
FOUR = [
    {"label": "baseline_depth", "overrides": {"model.tasks": ["depth"], "model.pathway": "none"}},
    {"label": "baseline_lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}},
    {"label": "simple_pathways", "overrides": {"model.pathway": "conv"}},
    {"label": "softennet"},
]


def _cli(args: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s of the whole process tree) of one ``softennet`` command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "softennet.cli", *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise RuntimeError(f"softennet {' '.join(args)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run(quick: bool = True) -> dict:
    base = TINY_BASE if quick else FULL_BASE
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "SOFTENNET_CACHE": str(tmp / "cache"), "PYTHONUNBUFFERED": "1"}
        cfg_file = _write(tmp / "variant.yaml", {**base, "model": {"pathway": "pac"}})
        one = _write(tmp / "one.yaml", {"name": "one", "base": "variant.yaml", "variants": [{"label": "softennet"}]})
        four = _write(tmp / "four.yaml", {"name": "four", "base": {k: v for k, v in base.items()}, "variants": FOUR})

        # warm-up (untimed): renders the phantom into the shared cache, warms the page cache
        _cli(["train", str(cfg_file), "--run-dir", str(tmp / "warmup"), "--quiet"], env)

        train_runs, sweep_runs = [], []
        for r in range(repeats):  # interleaved, so load changes on a shared machine hit both alike
            train_runs.append(_cli(["train", str(cfg_file), "--run-dir", str(tmp / f"train{r}"), "--quiet"], env))
            sweep_runs.append(_cli(["sweep", "run", str(one), "--store", str(tmp / f"store{r}"), "--workers", "1",
                                    "--quiet"], env))
        w1_runs, w2_runs = [], []
        for r in range(repeats):
            w1_runs.append(_cli(["sweep", "run", str(four), "--store", str(tmp / f"w1-{r}"), "--workers", "1",
                                 "--quiet"], env))
            w2_runs.append(_cli(["sweep", "run", str(four), "--store", str(tmp / f"w2-{r}"), "--workers", "2",
                                 "--quiet"], env))
    best = lambda runs, i: min(r[i] for r in runs)  # noqa: E731
    t_train, t_sweep, w1, w2 = best(train_runs, 0), best(sweep_runs, 0), best(w1_runs, 0), best(w2_runs, 0)
    c_train, c_sweep = best(train_runs, 1), best(sweep_runs, 1)
    rnd = lambda runs: [[round(w, 2), round(c, 2)] for w, c in runs]  # noqa: E731
    return {
        "rows": [
            {"what": "one variant: softennet train", "wall_s": round(t_train, 2), "cpu_s": round(c_train, 2),
             "runs_wall_cpu": rnd(train_runs)},
            {"what": "one variant: softennet sweep run --workers 1", "wall_s": round(t_sweep, 2),
             "cpu_s": round(c_sweep, 2), "runs_wall_cpu": rnd(sweep_runs)},
            {"what": "4 variants: sweep run --workers 1", "wall_s": round(w1, 2), "runs_wall_cpu": rnd(w1_runs)},
            {"what": "4 variants: sweep run --workers 2", "wall_s": round(w2, 2), "runs_wall_cpu": rnd(w2_runs)},
        ],
        "harness_overhead_fraction": round((t_sweep - t_train) / t_train, 4),
        "harness_overhead_cpu_fraction": round((c_sweep - c_train) / c_train, 4),
        "workers2_speedup": round(w1 / w2, 3),
        "repeats": repeats,
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average_1m_at_end": round(os.getloadavg()[0], 2),
        "config": "quick (32 px, 4 steps)" if quick else "full (64 px, 2 epochs x 12 steps)",
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick="--full" not in sys.argv), indent=2))
