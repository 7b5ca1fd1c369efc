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
        rows = res.get("rows")
        if rows:
            cols = list(rows[0].keys())
            lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
            lines.append("")
        for key, value in res.items():
            if key != "rows":
                lines.append(f"- **{key}**: {_fmt(value)}")
        lines.append("")
    return "\n".join(lines)


def run_all(names: list[str], quick: bool, device: str, out: Path | None) -> dict:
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
    if out is not None:
        from softennet.runfiles import atomic_write_json, atomic_write_text

        out.mkdir(parents=True, exist_ok=True)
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
    args = ap.parse_args(argv)
    results = run_all(args.only or discover(), args.quick, args.device, None if args.no_write else args.out)
    return 1 if any("error" in r for r in results["benchmarks"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
