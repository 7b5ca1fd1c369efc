"""``softennet eval RUN_DIR``: re-evaluate a trained run's checkpoint on its test (or val) split."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def evaluate_run(run_dir: Path, split: str = "test", checkpoint: str = "best", device: str | None = None,
                 max_frames: int | None = None, progress=None) -> dict:
    """Load ``run_dir/config.yaml`` and ``run_dir/checkpoints/<checkpoint>.pt`` (best | last) with
    :func:`softennet.checkpoint.load_run`, build the split's dataset, and return
    :func:`softennet.metrics.evaluate`'s metrics plus provenance keys ``split``, ``checkpoint``,
    ``epochs_completed``, ``global_step`` (the checkpoint's) and ``camera_model``."""
    from softennet.checkpoint import load_run
    from softennet.data.pairs import build_datasets
    from softennet.errors import DataError, UserError
    from softennet.metrics import evaluate
    from softennet.train import resolve_device

    run = load_run(run_dir, checkpoint)
    dev = resolve_device(device or run.config.device)
    run.model.to(dev)
    datasets = build_datasets(run.config.data, seed=run.config.seed)
    if split not in datasets:
        raise UserError(f"--split: expected one of {', '.join(datasets)}, got {split!r}")
    dataset = datasets[split]
    if len(dataset) == 0:
        raise DataError(f"data: the {split} split of {run.config.data.dataset} has no frames")
    metrics = evaluate(run.model, dataset, run.config.eval, dev, max_frames=max_frames, progress=progress)
    metrics.update({"split": split, "checkpoint": checkpoint, "epochs_completed": run.meta.epochs_completed,
                    "global_step": run.meta.global_step, "camera_model": dataset.camera_model})
    return metrics


def _print_table(metrics: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from softennet.metrics import format_metrics

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value in format_metrics(metrics):
        table.add_row(name, value)
    Console().print(table)


def _run(args: argparse.Namespace) -> int:
    from softennet.errors import UserError

    if args.max_frames is not None and args.max_frames < 1:
        raise UserError(f"--max-frames: expected a positive number, got {args.max_frames}")
    metrics = evaluate_run(Path(args.run_dir), split=args.split, checkpoint=args.checkpoint, device=args.device,
                           max_frames=args.max_frames, progress=not (args.json or args.quiet))
    if args.json:
        print(json.dumps(metrics, indent=2, sort_keys=True))
    else:
        _print_table(metrics, f"{args.run_dir}: {args.checkpoint}.pt on {args.split} "
                     f"({metrics['epochs_completed']} epochs completed, step {metrics['global_step']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="re-evaluate a run's checkpoint on its test or val split",
                       description="Rebuild the model of RUN_DIR/config.yaml, load RUN_DIR/checkpoints/"
                       "<checkpoint>.pt and evaluate it: depth metrics (per-image median scaling, docs/method.md#depth-metrics) "
                       "and lumen IoU over the split.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by 'softennet train'")
    p.add_argument("--split", choices=["test", "val"], default="test", help="which split (default: test)")
    p.add_argument("--checkpoint", choices=["best", "last"], default="best", help="which checkpoint (default: best)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override the configured device")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate at most this many (evenly spaced) frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_run)
