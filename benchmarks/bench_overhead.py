"""Where one phantom run's wall time goes: the training steps against everything around them.

Trains the phantom sweeps' base configuration (``sweeps/phantom/base.yaml``, the two-task PAC model
every table shares) through the real :class:`softennet.training.train.Trainer`, with timers wrapped around its
phases, and reports seconds and shares of the run's wall time for:

- ``startup``: a fresh interpreter importing the trainer (``python -c "import softennet.training.train"``,
  measured in a subprocess; the sweep's local executor pays it once per sweep, in its forkserver);
- ``setup``: building the trainer: the data index (phantom cache lookup, or its rendering on first
  use), the networks, the optimiser;
- ``train_steps``: :meth:`Trainer.train_step` (forward, losses, backward, Adam);
- ``data``: waiting for the DataLoader's batches (decoding frames, collating);
- ``val_eval`` / ``test_eval``: evaluation during training, and the end of the run (the test
  evaluation, the per-frame table, ``metrics.json``);
- ``checkpoints``: writing ``last.pt`` / ``best.pt``; ``tensorboard``: the event files (scalars and
  each evaluation's frame grid, ``logging.tensorboard``); and ``other`` (metrics.jsonl, the LR
  schedule, the rest).

``python -m benchmarks.bench_overhead [--config FILE] [--steps N] [--set KEY=VALUE ...]``: ``--steps``
caps ``train.max_steps_per_epoch`` (the overheads stay those of the full configuration; only the
training part shrinks). ``quick``: a 32x32 toy configuration.
"""
from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from benchmarks.threads import torch_threads

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "sweeps" / "phantom" / "base.yaml"
QUICK = {"data.phantom": {"seed": 0, "sequences": 3, "frames": 10, "size": 32, "camera": "pinhole"},
         "data.height": 32, "data.width": 32, "data.max_eval_frames": 4, "train.epochs": 2,
         "train.batch_size": 2, "train.max_steps_per_epoch": 2, "train.checkpoint_every_steps": 2}
PHASES = ("startup", "setup", "train_steps", "data", "val_eval", "test_eval", "checkpoints", "tensorboard", "other")


def startup_seconds(repeats: int = 2) -> tuple[float, float]:
    """(wall, CPU) seconds, the best of ``repeats``, of a fresh interpreter importing the trainer
    (what a run in a new process pays)."""
    best_wall = best_cpu = float("inf")
    for _ in range(repeats):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import softennet.training.train"], check=True, cwd=ROOT)
        best_wall = min(best_wall, time.perf_counter() - t0)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        best_cpu = min(best_cpu, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return best_wall, best_cpu


class _Timers:
    """Wall seconds, CPU seconds (this process) and calls per phase, accumulated by wrapping a
    trainer's bound methods. On a shared machine the CPU seconds of a one-thread run are the better
    estimate of what the phase takes on an idle core."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    @contextlib.contextmanager
    def phase(self, name: str, count: bool = True):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0
            self.cpu[name] += time.process_time() - c0
            self.calls[name] += int(count)

    def wrap(self, fn, phase):
        def timed(*args, **kwargs):
            with self.phase(phase(*args, **kwargs) if callable(phase) else phase):
                return fn(*args, **kwargs)
        return timed

    def timed_iter(self, iterable, phase: str):
        it = iter(iterable)
        while True:
            with self.phase(phase, count=False):
                try:
                    item = next(it)
                except StopIteration:
                    return
            self.calls[phase] += 1
            yield item


def _instrument(trainer, timers: _Timers) -> None:
    trainer.train_step = timers.wrap(trainer.train_step, "train_steps")
    trainer.evaluate = timers.wrap(trainer.evaluate, "val_eval")  # the trainer's validation
    trainer.finish = timers.wrap(trainer.finish, "test_eval")  # test evaluation, per-frame table, metrics.json
    trainer.save = timers.wrap(trainer.save, "checkpoints")
    tb = getattr(trainer, "tb", None)
    if tb is not None:  # TensorBoard event files (logging.tensorboard)
        tb.train = timers.wrap(tb.train, "tensorboard")
        tb.evaluation = timers.wrap(tb.evaluation, "tensorboard")
    if hasattr(trainer, "save_final"):  # (absent before the checkpoint policy of issue 13)
        trainer.save_final = timers.wrap(trainer.save_final, "checkpoints")
    make_loader = trainer._loader
    trainer._loader = lambda *args: timers.timed_iter(make_loader(*args), "data")


def profile_run(config, overrides: dict, root: Path) -> dict:
    """Train ``config`` with ``overrides`` into ``root/run`` with every phase timed; the breakdown."""
    from softennet.config import load_config
    from softennet.training.train import Trainer

    cfg = load_config(config, overrides)
    timers = _Timers()
    t0, c0 = time.perf_counter(), time.process_time()
    with timers.phase("setup"):
        trainer = Trainer(cfg, root / "run", progress=False)
    _instrument(trainer, timers)
    trainer.run()
    total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    timers.seconds["other"] = total - sum(timers.seconds.values())
    timers.cpu["other"] = total_cpu - sum(timers.cpu.values())
    sizes = {p.name: p.stat().st_size for p in (root / "run" / "checkpoints").glob("*.pt")}
    return {"seconds": dict(timers.seconds), "cpu": dict(timers.cpu), "calls": dict(timers.calls),
            "run_s": total, "run_cpu_s": total_cpu,
            "steps": trainer.global_step, "pairs": trainer.global_step * cfg.train.batch_size,
            "precision": getattr(getattr(trainer, "precision", None), "name", "fp32 (no train.precision)"),
            "checkpoint_bytes": sizes}


def breakdown(config=BASE, overrides: dict | None = None, threads: int | None = 1) -> dict:
    """Startup plus one profiled run; rows of (phase, seconds, share of startup + run)."""
    with torch_threads(threads) as used_threads:
        startup, startup_cpu = startup_seconds()
        with tempfile.TemporaryDirectory() as tmp:
            prof = profile_run(config, dict(overrides or {}), Path(tmp))
    seconds = {"startup": startup, **prof["seconds"]}
    cpu = {"startup": startup_cpu, **prof["cpu"]}
    whole, whole_cpu = startup + prof["run_s"], startup_cpu + prof["run_cpu_s"]
    rows = [{"phase": p, "seconds": round(seconds.get(p, 0.0), 3), "cpu_s": round(cpu.get(p, 0.0), 3),
             "calls": 1 if p == "startup" else prof["calls"].get(p, 0),
             "share": round(seconds.get(p, 0.0) / whole, 4), "cpu_share": round(cpu.get(p, 0.0) / whole_cpu, 4)}
            for p in PHASES]
    outside = whole - seconds.get("train_steps", 0.0)
    outside_cpu = whole_cpu - cpu.get("train_steps", 0.0)
    return {"rows": rows, "config": os.path.relpath(config, ROOT) if Path(str(config)).is_absolute() else str(config),
            "overrides": overrides or {}, "threads": used_threads,
            "precision": prof["precision"], "steps": prof["steps"], "pairs": prof["pairs"],
            "run_with_startup_s": round(whole, 3), "run_with_startup_cpu_s": round(whole_cpu, 3),
            "outside_train_steps_s": round(outside, 3), "outside_train_steps_cpu_s": round(outside_cpu, 3),
            "outside_share": round(outside / whole, 4), "outside_cpu_share": round(outside_cpu / whole_cpu, 4),
            "checkpoint_MB": {k: round(v / 2**20, 2) for k, v in prof["checkpoint_bytes"].items()}}


def run(quick: bool = False) -> dict:
    if quick:
        with tempfile.TemporaryDirectory() as tmp:
            return breakdown("cpu", {**QUICK, "data.cache_dir": str(Path(tmp) / "cache")})
    return breakdown(BASE)


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    import yaml

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_overhead", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(BASE), help="configuration (default: sweeps/phantom/base.yaml)")
    ap.add_argument("--steps", type=int, help="cap train.max_steps_per_epoch (overheads unchanged)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a dotted key")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, as a sweep worker on 2 cores)")
    args = ap.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.steps:
        overrides["train.max_steps_per_epoch"] = args.steps
    print(json.dumps(breakdown(args.config, overrides, args.threads), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
