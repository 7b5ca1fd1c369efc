"""Benchmark runner: ``python -m benchmarks [--quick] [--only NAME ...] [--device cpu|cuda] [--out DIR]``.

Runs every ``benchmarks/bench_*.py`` module's ``run(quick: bool, device: str) -> dict`` and writes
``reports/benchmarks/results.json`` and ``results.md`` with the machine description. Each benchmark
reports ratios measured inside one run (so machine noise mostly cancels) beside absolute figures.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def discover() -> list[str]:
    return sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))


def machine() -> dict:
    import torch

    info = {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "torch": torch.__version__, "cuda": torch.cuda.is_available()}
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    from softennet.precision import cpu_features, cpu_has_native_bf16

    features = cpu_features()
    info["cpu_features"] = sorted(k for k, v in features.items() if v)
    info["cpu_vector_isa"] = cpu_vector_isa()
    info["cpu_native_bf16"] = cpu_has_native_bf16(features)
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def cpu_vector_isa() -> str:
    """The widest vector instruction set torch's CPU kernels use here, as torch names it
    (``torch.backends.cpu.get_cpu_capability()``: e.g. AVX2 for 256-bit, AVX512 for 512-bit vectors,
    DEFAULT for none of them), else the widest in ``/proc/cpuinfo``'s flags."""
    import torch

    try:
        return torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        from softennet.precision import _proc_cpuinfo_flags

        flags = _proc_cpuinfo_flags()
        return "AVX512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "DEFAULT"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items())
    if isinstance(value, list):
        return "; ".join(_fmt(v) for v in value)
    return str(value)


def to_markdown(results: dict) -> str:
    lines = ["# Benchmarks", "", f"Command: `{results['command']}`  ", f"Date: {results['date']}  ",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in results["machine"].items()), ""]
    for name, res in results["benchmarks"].items():
        lines += [f"## {name}", ""]
        if "error" in res:
            lines += ["FAILED: " + res["error"].splitlines()[-1], ""]
            continue
        measured = res.get("measured")
        if measured:
            m = measured.get("machine") or {}
            lines += [f"Measured {measured.get('date')} by `{measured.get('command')}` on "
                      f"{m.get('cpu_model', m.get('processor'))} ({m.get('cpu_vector_isa', 'vector ISA not recorded')}, "
                      f"{m.get('cpu_count')} CPUs, torch {m.get('torch')})", ""]
        rows = res.get("rows")
        if rows:
            cols = list(dict.fromkeys(k for r in rows for k in r))  # every row's keys, first-seen order
            lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
            lines.append("")
        for key, value in res.items():
            if key not in ("rows", "measured"):
                lines.append(f"- **{key}**: {_fmt(value)}")
        lines.append("")
    return "\n".join(lines)


def merged(previous: dict, new: dict) -> dict:
    """``new``'s benchmarks written over ``previous``'s, the others kept. Each benchmark keeps its own
    ``measured`` (date, command, machine); one from before that field existed gets the old file's."""
    kept = {name: {**res, "measured": res.get("measured") or {k: previous.get(k) for k in ("date", "command", "machine")}}
            for name, res in previous.get("benchmarks", {}).items() if name not in new["benchmarks"]}
    return {**new, "benchmarks": {**kept, **new["benchmarks"]}}


def run_all(names: list[str], quick: bool, device: str, out: Path | None, merge: bool = False) -> dict:
    results = {"command": " ".join(["python -m benchmarks", *sys.argv[1:]]), "date": time.strftime("%Y-%m-%d %H:%M"),
               "quick": quick, "machine": machine(), "benchmarks": {}}
    for name in names:
        mod = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"== {name} ({'quick' if quick else 'full'}) ==", flush=True)
        t0 = time.perf_counter()
        try:
            kwargs = {"quick": quick}
            if "device" in inspect.signature(mod.run).parameters:
                kwargs["device"] = device
            res = mod.run(**kwargs)
        except Exception:
            res = {"error": traceback.format_exc()}
            print(res["error"], file=sys.stderr)
        res["bench_wall_s"] = round(time.perf_counter() - t0, 2)
        results["benchmarks"][name] = res
        print(json.dumps(res, indent=1, default=str)[:4000], flush=True)
    for res in results["benchmarks"].values():
        res["measured"] = {"date": results["date"], "command": results["command"], "machine": results["machine"]}
    if out is not None:
        from softennet.runfiles import atomic_write_json, atomic_write_text

        out.mkdir(parents=True, exist_ok=True)
        if merge and (out / "results.json").is_file():
            results = merged(json.loads((out / "results.json").read_text()), results)
        atomic_write_json(out / "results.json", results)
        atomic_write_text(out / "results.md", to_markdown(results))
        print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes: checks the benchmarks work, numbers mean little")
    ap.add_argument("--only", nargs="+", choices=discover(), help="run only these benchmarks")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "benchmarks",
                    help="output folder (default reports/benchmarks)")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--merge", action="store_true",
                    help="keep the other benchmarks of the output folder's results.json (each records its "
                         "own date and machine) instead of replacing the file")
    args = ap.parse_args(argv)
    results = run_all(args.only or discover(), args.quick, args.device, None if args.no_write else args.out,
                      merge=args.merge)
    return 1 if any("error" in r for r in results["benchmarks"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
