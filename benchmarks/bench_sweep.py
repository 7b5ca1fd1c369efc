"""Sweep harness overhead and parallel speed-up, measured with the real commands.

1. Overhead: one variant through ``softennet sweep run`` (local executor, one worker: a forkserver
   worker process, the lease and its heartbeat, status files, progress files, the scheduler's poll)
   against ``softennet train`` on the same configuration, both fresh processes, alternated and
   repeated. On a shared machine the training itself varies by more than the harness costs, so the
   harness's cost is isolated: (sweep wall - the train() time the worker records in status.json)
   - (the CLI's own start-up: interpreter + imports, which ``softennet train`` pays as well);
   overhead = that / the best ``softennet train`` wall. The raw wall ratio is reported beside it.
2. Speed-up: four small variants (``quick``: two) with ``--workers 1`` and with ``--workers 2``
   (each worker then gets half the CPU threads), each into a fresh store. Speed-up = wall(1) / wall(2).

An untimed warm-up renders the phantom into a shared cache first, so rendering is not counted: a
``softennet train`` run (which also warms the page cache), in ``quick`` the renderer called here.
"""
from __future__ import annotations

import json
import os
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
    "data": {"dataset": "phantom", "phantom": {"seed": 0, "sequences": 3, "frames": 16, "size": 64},
             "height": 64, "width": 64, "max_eval_frames": 8},
    "train": {"epochs": 1, "batch_size": 4, "max_steps_per_epoch": 8, "checkpoint_every_steps": 8},
    "device": "cpu",
}
FOUR = [
    {"label": "baseline_depth", "overrides": {"model.tasks": ["depth"], "model.pathway": "none"}},
    {"label": "baseline_lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}},
    {"label": "simple_pathways", "overrides": {"model.pathway": "conv"}},
    {"label": "softennet"},
]


def _cli(args: list[str], env: dict) -> float:
    """Wall seconds of one ``softennet`` command, launch to exit."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "softennet.cli", *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"softennet {' '.join(args)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return wall


def _python(code: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "; ".join(code)], env=env, check=True)
    return time.perf_counter() - t0


def _warm_up(cfg_file: Path, tmp: Path, env: dict, quick: bool) -> None:
    """Untimed: render the phantom into the shared cache (full: through a ``softennet train`` run,
    which also warms the page cache; quick: the renderer in this process, without a CLI start-up)."""
    if not quick:
        _cli(["train", str(cfg_file), "--run-dir", str(tmp / "warmup"), "--quiet"], env)
        return
    from softennet.config import load_config
    from softennet.data.phantom import ensure_phantom, options_from_config

    ensure_phantom(options_from_config(load_config(cfg_file).data.phantom), env["SOFTENNET_CACHE"], progress=False)


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run(quick: bool = True) -> dict:
    base = TINY_BASE if quick else FULL_BASE
    repeats = 1 if quick else 2
    variants = FOUR[::3] if quick else FOUR  # quick: the depth baseline and SoftEnNet
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "SOFTENNET_CACHE": str(tmp / "cache"), "PYTHONUNBUFFERED": "1"}
        cfg_file = _write(tmp / "variant.yaml", {**base, "model": {"pathway": "pac"}})
        one = _write(tmp / "one.yaml", {"name": "one", "base": "variant.yaml", "variants": [{"label": "softennet"}]})
        several = _write(tmp / "several.yaml", {"name": "several", "base": {k: v for k, v in base.items()},
                                                "variants": variants})

        from softennet.sweep.spec import load_sweep

        spec_id = load_sweep(one).variants[0].id
        _warm_up(cfg_file, tmp, env, quick)

        train_runs, sweep_runs, around, startup = [], [], [], []
        for r in range(repeats):  # interleaved, so load changes on a shared machine hit both alike
            train_runs.append(_cli(["train", str(cfg_file), "--run-dir", str(tmp / f"train{r}"), "--quiet"], env))
            sweep_runs.append(_cli(["sweep", "run", str(one), "--store", str(tmp / f"store{r}"), "--workers", "1",
                                    "--quiet"], env))
            inner = json.loads((tmp / f"store{r}" / spec_id / "status.json").read_text())["wall_s"]
            around.append(sweep_runs[-1] - inner)  # everything the sweep path spends outside train()
            startup.append(_python(["import softennet.cli, softennet.config, softennet.training.train"], env))
        w1 = _cli(["sweep", "run", str(several), "--store", str(tmp / "w1"), "--workers", "1", "--quiet"], env)
        w2 = _cli(["sweep", "run", str(several), "--store", str(tmp / "w2"), "--workers", "2", "--quiet"], env)
    t_train, t_sweep = min(train_runs), min(sweep_runs)
    # `softennet train` also pays interpreter + torch start-up before train(); what the harness adds
    # beyond that is the cost around train() in the sweep path minus the CLI's own start-up
    added = min(around) - min(startup)
    return {
        "rows": [
            {"what": "one variant: softennet train (wall)", "best_s": round(t_train, 2),
             "runs_s": [round(x, 2) for x in train_runs]},
            {"what": "one variant: softennet sweep run --workers 1 (wall)", "best_s": round(t_sweep, 2),
             "runs_s": [round(x, 2) for x in sweep_runs]},
            {"what": "sweep path outside train() (wall - status.json wall_s)", "best_s": round(min(around), 2),
             "runs_s": [round(x, 2) for x in around]},
            {"what": "CLI start-up: import softennet.cli/config/train", "best_s": round(min(startup), 2),
             "runs_s": [round(x, 2) for x in startup]},
            {"what": f"{len(variants)} variants: sweep run --workers 1 (wall)", "best_s": round(w1, 2)},
            {"what": f"{len(variants)} variants: sweep run --workers 2 (wall)", "best_s": round(w2, 2)},
        ],
        "harness_added_s": round(added, 3),
        "harness_overhead_fraction": round(added / t_train, 4),
        "wall_ratio_sweep_over_train": round(t_sweep / t_train, 4),
        "workers2_speedup": round(w1 / w2, 3),
        "repeats": repeats,
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average_1m_at_end": round(os.getloadavg()[0], 2),
        "config": "quick (32 px, 4 steps)" if quick else "full (64 px, 1 epoch x 8 steps, batch 4)",
    }


if __name__ == "__main__":
    print(json.dumps(run(quick="--full" not in sys.argv), indent=2))
