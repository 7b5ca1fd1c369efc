"""``softennet eval RUN_DIR``: re-evaluate a trained run's checkpoint on its test (or val) split and
write the per-frame table of what it evaluated (:mod:`softennet.evaluation.run_eval`), or with ``--data
DATASET:ROOT`` evaluate it on another dataset (:mod:`softennet.evaluation.eval_data`)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def evaluate_run(run_dir: Path, split: str = "test", checkpoint: str = "best", device: str | None = None,
                 max_frames: int | None = None, progress=None) -> dict:
    """The metrics of :func:`softennet.evaluation.run_eval.evaluate_checkpoint`:
    :func:`softennet.evaluation.metrics.evaluate`'s metrics of ``run_dir/checkpoints/<checkpoint>.pt``
    (best | last) on ``split``, plus provenance keys ``split``, ``checkpoint``, ``epochs_completed``,
    ``global_step`` (the checkpoint's) and ``camera_model``."""
    from softennet.evaluation.run_eval import evaluate_checkpoint

    return evaluate_checkpoint(run_dir, split, checkpoint, device, max_frames, progress).metrics


def _print_table(metrics: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from softennet.evaluation.metrics import format_metrics

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value in format_metrics(metrics):
        table.add_row(name, value)
    Console().print(table)


def _write_frames(evaluation, path: str | None) -> None:
    """The per-frame table of what was evaluated (run_eval.write_run_frames); a --max-frames subset
    only where --frames-csv names a file. Replacing the run's own metrics_frames.csv checks it
    against metrics.json (a warning where they disagree)."""
    import sys
    import warnings

    from softennet.evaluation.frames_csv import FRAMES_FILE
    from softennet.evaluation.run_eval import check_run_frames, write_run_frames

    if evaluation.subset and path is None:
        print("per-frame table not written: --max-frames evaluates a subset (give --frames-csv FILE)",
              file=sys.stderr)
        return
    written = write_run_frames(evaluation, path)
    if written == evaluation.run_dir / FRAMES_FILE:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_run_frames(evaluation.run_dir)
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
    print(f"per-frame metrics: {written}", file=sys.stderr)


def _on_data(args: argparse.Namespace) -> tuple[dict, str]:
    """``--data DATASET:ROOT``: the run on another dataset, written to RUN_DIR/eval/<dataset>-<digest>/;
    its metrics and what was evaluated."""
    from softennet.bars import event_bars
    from softennet.errors import UserError
    from softennet.evaluation.eval_data import EvalTarget, evaluate_on

    if args.frames_csv is not None:
        raise UserError("--frames-csv: not with --data (its per-frame table goes to RUN_DIR/eval/<dataset>-<digest>/)")
    target = EvalTarget.parse(args.data, split=args.split, sequences=args.sequences)
    with event_bars(enabled=not (args.json or args.quiet)) as progress:
        metrics = evaluate_on(Path(args.run_dir), target, checkpoint=args.checkpoint, device=args.device,
                              max_frames=args.max_frames, progress=progress)
    return metrics, f"{target.describe()}, written to {metrics['folder']}"


def _run(args: argparse.Namespace) -> int:
    from softennet.bars import event_bars
    from softennet.errors import UserError
    from softennet.evaluation.run_eval import evaluate_checkpoint

    if args.max_frames is not None and args.max_frames < 1:
        raise UserError(f"--max-frames: expected a positive number, got {args.max_frames}")
    what = args.split
    if args.data is not None:
        metrics, what = _on_data(args)
    elif args.split == "all" or args.sequences is not None:
        raise UserError("--split all and --sequences: only with --data DATASET:ROOT (a run's own data is "
                        "evaluated on its test or val split)")
    else:
        with event_bars(enabled=not (args.json or args.quiet)) as progress:
            evaluation = evaluate_checkpoint(Path(args.run_dir), split=args.split, checkpoint=args.checkpoint,
                                             device=args.device, max_frames=args.max_frames, progress=progress)
        metrics = evaluation.metrics
        _write_frames(evaluation, args.frames_csv)
    if args.json:
        print(json.dumps(metrics, indent=2, sort_keys=True))
    else:
        _print_table(metrics, f"{args.run_dir}: {args.checkpoint}.pt on {what} "
                     f"({metrics['epochs_completed']} epochs completed, step {metrics['global_step']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="re-evaluate a run's checkpoint on its test or val split",
                       description="Rebuild the model of RUN_DIR/config.yaml, load RUN_DIR/checkpoints/"
                       "<checkpoint>.pt and evaluate it: depth metrics (per-image median scaling, docs/method.md#depth-metrics) "
                       "and lumen IoU over the split. Writes the per-frame metrics beside the run's own "
                       "(docs/method.md#per-frame-metrics). With --data DATASET:ROOT it evaluates on another "
                       "dataset (its own camera, frames resized to the run's input size) and writes the metrics "
                       "and per-frame metrics to RUN_DIR/eval/<dataset>-<digest>/ (docs/method.md#other-datasets).")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by 'softennet train'")
    p.add_argument("--data", metavar="DATASET:ROOT", help="evaluate on another dataset: phantom, simcol3d, ucl2019 "
                   "or frames, and its folder (e.g. simcol3d:/data/SyntheticColon_I)")
    p.add_argument("--split", choices=["test", "val", "all"], default="test",
                   help="which split (default: test; all: every sequence, with --data)")
    p.add_argument("--sequences", metavar="A,B", help="with --data: these sequences instead of a split")
    p.add_argument("--checkpoint", choices=["best", "last"], default="best", help="which checkpoint (default: best)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override the configured device")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate at most this many (evenly spaced) frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--frames-csv", metavar="FILE", default=None,
                   help="where to write the per-frame metrics (default: RUN_DIR/metrics_frames.csv for the "
                        "test split with best.pt, RUN_DIR/metrics_frames_<split>[_<checkpoint>].csv otherwise)")
    p.set_defaults(func=_run)
