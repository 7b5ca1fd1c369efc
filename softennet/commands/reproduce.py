"""``softennet reproduce``: the main job, end to end on the embedded phantom.

Stages (the sweeps stage skips finished runs and resumes interrupted ones, so an interrupted job
continues where it stopped; the later stages are quick and are redone from what is on disk):
1. sweeps: the CPU-sized twins of the paper's Tables I-III (``sweeps/phantom/``), run together so the
   shared variants train once; the phantom renders into its cache on first use;
2. report: Tables I-III in every format with figures and provenance (``reports/phantom-cpu/``);
3. export: the Table III run (all its variants predict depth and lumen) with the best mean IoU, since
   a steering robot needs the lumen, to ONNX, verified against PyTorch with onnxruntime, with its card;
4. predict: the exported model on a held-out phantom sequence (rendered with another seed), with its
   lumen centres compared to the ground truth (``<out>/predict/``).
Wall time of each stage goes to ``<out>/stages.json``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

DEFAULT_SWEEPS = ("sweeps/phantom/table1.yaml", "sweeps/phantom/table2.yaml", "sweeps/phantom/table3.yaml")


def _stage(name: str, argv: list[str], timings: dict) -> None:
    from rich.console import Console

    from softennet.cli import main as cli_main

    console = Console(stderr=True)
    console.rule(f"[bold]{name}[/]: softennet {' '.join(argv)}")
    t0 = time.perf_counter()
    rc = cli_main(argv)
    timings[name] = {"seconds": round(time.perf_counter() - t0, 1), "command": "softennet " + " ".join(argv),
                     "exit_code": rc}
    if rc:
        raise SystemExit(f"stage '{name}' failed with exit code {rc}; fix it and rerun `softennet reproduce`, "
                         "finished work is kept")


def _heldout_sequence(sweep_path: str, seed_offset: int = 1000) -> Path:
    """Render (once) one phantom sequence with an unseen seed and the sweep's rendering parameters."""
    from softennet.data.phantom import ensure_phantom, options_from_config
    from softennet.sweep.spec import load_sweep

    spec = load_sweep(sweep_path)
    data_cfg = spec.variants[0].config.data
    phantom = data_cfg.phantom.model_copy(update={"seed": data_cfg.phantom.seed + seed_offset, "sequences": 1})
    from softennet.data.pairs import default_cache_root

    root = ensure_phantom(options_from_config(phantom), default_cache_root(data_cfg))
    frames = sorted(p for p in Path(root).glob("Frames_*") if p.is_dir())
    return frames[0]


def _run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    sweeps = list(args.sweeps or DEFAULT_SWEEPS)
    t_all = time.perf_counter()
    run_args = ["sweep", "run", *sweeps, "--store", args.store, "--executor", args.executor]
    if args.executor != "inline":
        run_args += ["--workers", str(args.workers)]
    _stage("sweeps", run_args, timings)
    _stage("report", ["report", *sweeps, "--store", args.store, "--out", str(out)], timings)
    model_dir = out / "model"
    # the robot needs both outputs, so the winner is taken from the sweep whose variants all predict
    # depth and lumen (by default Table III: the SoftEnNet family) under that sweep's selection rule
    export_spec = args.export_sweep or sweeps[-1]
    export_args = ["export", export_spec, "--store", args.store, "--out", str(model_dir)]
    if args.export_metric:
        export_args += ["--metric", args.export_metric, "--mode", args.export_mode]
    _stage("export", export_args, timings)
    if not args.skip_predict:
        t0 = time.perf_counter()
        frames = _heldout_sequence(sweeps[0])
        timings["render_heldout"] = {"seconds": round(time.perf_counter() - t0, 1), "frames": str(frames)}
        # the held-out sequence has ground-truth depth: predict compares its lumen centres with it
        predict_out = args.predict_out or str(out / "predict")
        _stage("predict", ["predict", str(model_dir / "model.onnx"), str(frames), "--out", predict_out,
                           "--reference-depth", str(frames)], timings)
    timings["total_seconds"] = round(time.perf_counter() - t_all, 1)
    from softennet.runfiles import atomic_write_text

    atomic_write_text(out / "stages.json", json.dumps(timings, indent=2))
    print(json.dumps(timings, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the main job: phantom sweeps -> report -> export -> predict",
                       description=__doc__)
    p.add_argument("--sweeps", nargs="+", help=f"sweep specs (default: {' '.join(DEFAULT_SWEEPS)})")
    p.add_argument("--store", default="runs", help="run store (default runs/)")
    p.add_argument("--out", default="reports/phantom-cpu", help="report folder (default reports/phantom-cpu)")
    p.add_argument("--predict-out", help="predict output folder (default: <out>/predict)")
    p.add_argument("--export-sweep", help="sweep whose winner is exported (default: the last of --sweeps)")
    p.add_argument("--export-metric", default="mean_iou",
                   help="test metric that picks the exported winner (default mean_iou: steering needs the "
                   "lumen; empty string: the sweep's own select rule)")
    p.add_argument("--export-mode", default="max", choices=["min", "max"])
    p.add_argument("--executor", default="local", choices=["inline", "local", "ray"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-predict", action="store_true")
    p.set_defaults(func=_run)
