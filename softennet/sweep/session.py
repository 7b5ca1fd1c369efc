"""One ``sweep run``: check the data, train what is missing, then the ``eval_on`` evaluations.

:func:`run_session` is what ``softennet sweep run`` (:mod:`softennet.commands.sweep`) and
:func:`softennet.api.run_sweeps` both call; they differ only in how they show the result (the
command prints and exits with :attr:`SessionResult.exit_code`, the API returns the runs' states).
Neither is torch-free only through this module: the workers import torch when they train.
"""
from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

from softennet.sweep.datacheck import preflight
from softennet.sweep.eval_on import run_eval_on
from softennet.sweep.executors import make_executor
from softennet.sweep.progress import SweepDisplay
from softennet.sweep.scheduler import RunSummary, plan_runs, run_sweeps
from softennet.sweep.spec import SweepSpec
from softennet.sweep.store import RunStore


@dataclass
class SessionResult:
    """What :func:`run_session` did: the scheduler's ``summary``, the ``eval_on`` evaluations
    (``extra``, None when no sweep declares any or the run was interrupted) and the executor's name."""

    summary: RunSummary
    extra: Optional[object]
    executor: str

    @property
    def exit_code(self) -> int:
        """The command's exit status: the scheduler's, or 1 when an ``eval_on`` evaluation failed."""
        return max(self.summary.exit_code, 1 if self.extra is not None and self.extra.failed else 0)


def run_session(specs: list[SweepSpec], store: RunStore, *, rerun: Sequence[str] = (), executor: str = "local",
                workers: int = 1, address: Optional[str] = None, ray_local: bool = False,
                ray_cpus: Optional[int] = None, retries: Optional[int] = None, heartbeat_s: float = 10.0,
                quiet: bool = False, log: Optional[Callable[[str], None]] = None) -> SessionResult:
    """Plan (``rerun``: stale | failed | all), check every data source once (nothing is launched when
    one is unusable), train on ``executor`` (inline | local | ray) with ``workers`` slots, then run
    the sweeps' ``eval_on`` evaluations. Progress goes to stderr unless ``quiet``; ``log`` gets the
    data check's and evaluations' lines (default: stderr unless ``quiet``)."""

    if log is None:
        log = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))
    plan = plan_runs(specs, store, rerun=list(rerun))
    with contextlib.redirect_stdout(sys.stderr):  # a phantom rendered now must not mix into --json
        preflight(specs, plan.queue, log=log)
    pool = make_executor(executor, workers=workers, address=address, ray_local=ray_local, ray_cpus=ray_cpus,
                         resources=specs[0].resources)
    summary = run_sweeps(specs, store, pool, retries=retries, display=SweepDisplay(quiet=quiet),
                         heartbeat_s=heartbeat_s, plan=plan)
    extra = None if summary.interrupted else _eval_on(specs, store, log)
    return SessionResult(summary=summary, extra=extra, executor=pool.name)


def _eval_on(specs, store, log):
    """The sweeps' ``eval_on:`` datasets for every finished run (softennet/sweep/eval_on.py), or None."""
    if not any(spec.eval_on for spec in specs):
        return None

    return run_eval_on(specs, store, log=log)


def split_rerun(items) -> list[str]:
    """``["stale,failed", "all"]`` (``--rerun``, repeatable and comma-separated) -> ``["stale", "failed", "all"]``."""
    if isinstance(items, str):
        items = [items]
    return [r.strip() for item in (items or []) for r in item.split(",") if r.strip()]


__all__ = ["SessionResult", "run_session", "split_rerun"]
