"""Whole ``softennet train`` commands in fp32 and in bf16: the same configuration, timed end to end.

Each command is a fresh ``python -m softennet.cli train CONFIG --run-dir DIR --quiet --set ...
--set train.precision=P`` subprocess, so the figure includes what a user waits for: interpreter
start-up, data loading, training, evaluation and checkpoint writing. The phantom is rendered into the
cache before the first timed command, so no command pays for it. The commands alternate
(fp32, bf16, bf16, fp32, ... for ``repeats`` > 1) so that a change in the machine's load hits both;
``speedup`` is fp32's median wall time over bf16's (goal: at least 1.25 at 128x128 on a CPU with
native bfloat16).

Default configuration: ``sweeps/phantom/base.yaml`` at 128x128 (phantom rendered at 128) with a
short budget (:data:`DEFAULT_SET`). ``python -m benchmarks.bench_precision [--config FILE]
[--set KEY=VALUE ...] [--repeats N] [--device cpu|cuda]``; ``--set`` adds to (and overrides) the defaults.
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASE = ROOT / "sweeps" / "phantom" / "base.yaml"
DEFAULT_SET = {"data.height": 128, "data.width": 128, "data.phantom.size": 128,
               "train.epochs": 3, "train.max_steps_per_epoch": 10, "train.eval_every_epochs": 1,
               "data.max_eval_frames": 16}
QUICK_SET = {"data.height": 32, "data.width": 32, "data.phantom": {"seed": 0, "sequences": 3, "frames": 8, "size": 32},
             "train.epochs": 1, "train.max_steps_per_epoch": 1, "train.batch_size": 2, "data.max_eval_frames": 2}
PRECISIONS = ("fp32", "bf16")


def _order(repeats: int, precisions: tuple[str, ...] = PRECISIONS) -> list[str]:
    """fp32, bf16, bf16, fp32, fp32, bf16, ...: each precision ``repeats`` times, alternating."""
    order: list[str] = []
    for i in range(repeats):
        order += list(precisions) if i % 2 == 0 else list(reversed(precisions))
    return order


def _warm_phantom(config: str, overrides: dict) -> None:
    """Render the configuration's phantom into the cache (no-op when it is there already)."""
    from softennet.config import load_config
    from softennet.data.pairs import resolve_root

    cfg = load_config(config, overrides)
    if cfg.data.dataset == "phantom":
        resolve_root(cfg.data)


def _command(config: str, overrides: dict, precision: str, run_dir: Path, device: str) -> list[str]:
    import json

    sets = [f"{k}={json.dumps(v)}" for k, v in {**overrides, "train.precision": precision}.items()]
    return [sys.executable, "-m", "softennet.cli", "train", str(config), "--run-dir", str(run_dir), "--quiet",
            "--device", device, *[a for s in sets for a in ("--set", s)]]


def compare(config: str = str(BASE), overrides: dict | None = None, repeats: int = 1, device: str = "cpu",
            precisions: tuple[str, ...] = PRECISIONS) -> dict:
    """Time the fp32 and bf16 commands (see the module docstring); rows per command and the speedup
    (None unless both precisions ran). ``overrides``: the ``--set`` keys (None: :data:`DEFAULT_SET`)."""
    overrides = dict(DEFAULT_SET if overrides is None else overrides)
    _warm_phantom(config, overrides)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, precision in enumerate(_order(repeats, precisions)):
            cmd = _command(config, overrides, precision, Path(tmp) / f"{i}_{precision}", device)
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
            rows.append({"precision": precision, "wall_s": round(wall, 2), "order": i})
    median = {p: statistics.median(r["wall_s"] for r in rows if r["precision"] == p) for p in precisions}
    shown = os.path.relpath(config, ROOT) if Path(config).is_absolute() else config  # no machine paths in reports
    return {"rows": rows, "config": shown, "set": overrides, "device": device, "median_wall_s": median,
            "speedup": round(median["fp32"] / median["bf16"], 3) if len(median) == 2 else None, "goal_speedup": 1.25,
            "command": " ".join(["python", *_command(shown, overrides, "P", Path("DIR"), device)[1:]])}


def run(quick: bool = False, device: str = "cpu") -> dict:
    if quick:
        with tempfile.TemporaryDirectory() as tmp:
            return compare("cpu", {**QUICK_SET, "data.cache_dir": str(Path(tmp) / "cache")}, device=device)
    from softennet.precision import cpu_has_native_bf16

    if device == "cpu" and not cpu_has_native_bf16():
        # emulated bf16 runs about 20x slower than fp32 here: a whole bf16 command would take an hour
        return {**compare(device=device, precisions=("fp32",)),
                "note": "this CPU has no native bfloat16 (train.precision auto trains fp32 here): the bf16 "
                        "command was not run; the goal applies to CPUs with avx512_bf16 or amx_bf16"}
    return compare(device=device)


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    import yaml

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_precision", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(BASE), help="configuration (default: sweeps/phantom/base.yaml)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a dotted key")
    ap.add_argument("--repeats", type=int, default=1, help="commands per precision, alternating (default 1)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = ap.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    print(json.dumps(compare(args.config, {**DEFAULT_SET, **overrides}, args.repeats, args.device), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
