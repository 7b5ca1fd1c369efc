"""``softennet train CONFIG [--run-dir DIR | --store STORE]``: train one configuration.

With ``--run-dir`` it trains into that folder (resuming from its checkpoint). Without, it trains into
the run store (``runs/`` or ``--store``) under the configuration's id, through the sweep worker (the
run's lease, ``status.json``, ``log.txt``), exactly as ``sweep run`` would; a finished run is reported,
not retrained.
"""
from __future__ import annotations

import argparse
import json

from softennet.sweep.store import DEFAULT_ROOT


def _print_metrics(metrics: dict, as_json: bool) -> None:
    from softennet.metric_registry import METRICS, PAPER_COLUMNS

    if as_json:
        print(json.dumps(metrics, indent=2, sort_keys=True))
    else:
        shown = [METRICS[k] for k in PAPER_COLUMNS if k in metrics]
        print("test: " + "  ".join(f"{m.name}={m.format(metrics[m.name])}" for m in shown))


def _say(args: argparse.Namespace, text: str) -> None:
    """An informational line: on stdout, or on stderr under ``--json`` (whose stdout is the JSON only)."""
    import sys

    print(text, file=sys.stderr if args.json else sys.stdout)


def _run(args: argparse.Namespace) -> int:
    from softennet.bars import event_bars
    from softennet.sweep.options import parse_set
    from softennet.config import config_hash, load_config
    from softennet.errors import UserError
    from softennet.training.pseudo import resolve_source
    from softennet.training.train import train

    # data.lumen_labels.from as a run directory: its id enters this run's id
    cfg = resolve_source(load_config(args.config, parse_set(args.set)))
    if args.device:
        cfg.device = args.device
    if args.run_dir is None:
        return _train_in_store(cfg, args)
    if args.store:
        raise UserError("--store and --run-dir: give one (--run-dir trains into that folder, --store into "
                        "<store>/<id>)")
    _say(args, f"config {args.config} -> id {config_hash(cfg)}; run dir {args.run_dir}")
    with event_bars(enabled=not args.quiet) as progress:
        metrics = train(cfg, args.run_dir, progress=progress)
    _print_metrics(metrics, args.json)
    return 0


class _StoreProgress:
    """A progress bar fed by the run's ``progress.json`` (the worker writes it about once a second)."""

    def __init__(self, store, run_id: str):
        self.store, self.run_id = store, run_id
        self.bar = self.task = None

    def __call__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
        from softennet.bars import progress_bar

        info = self.store.progress(self.run_id) or {}
        if not info.get("total_steps"):
            return
        if self.bar is None:
            self.bar = progress_bar(TextColumn("[bold]train[/] ep {task.fields[epoch]}"), BarColumn(),
                                    MofNCompleteColumn(), TimeRemainingColumn(), TextColumn("{task.fields[rate]}"))
            self.task = self.bar.add_task("train", total=info["total_steps"], epoch=0, rate="")
            self.bar.start()
        rate = info.get("pairs_per_s")
        self.bar.update(self.task, completed=info.get("step") or 0, epoch=info.get("epoch") or 0,
                        rate=f"{rate:.1f} pairs/s" if isinstance(rate, (int, float)) else "")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _train_in_store(cfg, args: argparse.Namespace) -> int:
    """Train ``cfg`` into ``<store>/<id>`` through the sweep worker (its lease, status and log), or
    report the finished run."""
    import signal
    import sys

    from softennet.sweep.scheduler import config_task
    from softennet.sweep.state import Outcome
    from softennet.sweep.store import RunStore
    from softennet.sweep.worker import run_task

    store = RunStore(args.store or DEFAULT_ROOT)
    task = config_task(cfg, store, label=str(args.config))
    run_dir = store.run_dir(task.id)
    done = store.metrics(task.id)
    if done is not None:
        _say(args, f"run {task.id} is already done: {run_dir}")
        _print_metrics(done, args.json)
        return 0
    _say(args, f"config {args.config} -> id {task.id}; run dir {run_dir}")

    def _term(signum, frame):  # a batch scheduler's SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    display = None if args.quiet else _StoreProgress(store, task.id)
    try:
        result = run_task(task, on_progress=display)
    finally:
        if display is not None:
            display.close()
    if result.outcome in (Outcome.DONE, Outcome.SKIPPED):
        if result.outcome == Outcome.SKIPPED:
            _say(args, f"run {task.id} was finished by another process: {run_dir}")
        _print_metrics(result.metrics or store.metrics(task.id), args.json)
        _say(args, f"run dir: {run_dir}")
        return 0
    if result.outcome == Outcome.BUSY:
        lease = store.lease(task.id) or {}
        print(f"error: run {task.id} is being trained by another process (pid {lease.get('pid')} on "
              f"{lease.get('host')}): {run_dir}", file=sys.stderr)
        return 1
    if result.outcome == Outcome.INTERRUPTED:
        print(f"interrupted: rerun the same command to resume {run_dir}", file=sys.stderr)
        return 130
    print(f"error: run {task.id} {result.outcome}: {result.error}\n  log: {run_dir / 'log.txt'}", file=sys.stderr)
    return 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train one configuration into the run store (or a run directory)",
                       description="Train one configuration (preset name or YAML file) into the run store "
                       "under its id (runs/<id>/, with a lease: a second identical command finds it done or "
                       "running), or into --run-dir. Rerunning resumes from the last checkpoint.")
    p.add_argument("config", help="preset name (cpu, paper, paper_alpha_to_one) or a YAML config file")
    p.add_argument("--run-dir", help="output directory (config, metrics, checkpoints, log) instead of the store")
    p.add_argument("--store", help=f"run store to train into under the run's id (default {DEFAULT_ROOT}/)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted key (repeatable)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override the configured device")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final test metrics as JSON")
    p.set_defaults(func=_run)
