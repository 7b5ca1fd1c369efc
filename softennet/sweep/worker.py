"""Train one variant under its lease: what every executor runs, in whatever process it runs.

``run_task(task: Task) -> TaskResult``. Both are plain dataclasses (picklable: they travel through a
pipe to a worker process or to a Ray task). ``TaskResult.outcome`` is an
:class:`~softennet.sweep.state.Outcome`: ``done`` (trained now; ``metrics``, ``wall_s``,
``attempt``, ``resumed``), ``skipped`` (was already done), ``busy`` (another live process holds the
lease), ``failed`` (``error``, ``traceback``, ``log``), ``interrupted`` (Ctrl-C / SIGTERM;
resumable), ``lost`` (the lease was taken over) or ``no_store`` (this node does not see the
driver's run store: :mod:`softennet.sweep.marker`; nothing is touched); executors add ``crashed``
for a worker that died without reporting.

A task with ``replace`` set retrains its run from scratch (``sweep run --rerun``): under the run's
lease it trains into ``<store>/.rerun/<id>/`` (where an interrupted rerun resumes), and only when
that run is done swaps the folder into place (:func:`softennet.runfiles.exchange_dirs`) and deletes
the old one; until then every reader keeps seeing the old run.

Every attempt is recorded in ``status.json`` (:class:`~softennet.sweep.state.RunStatus`:
``attempts``, ``history``) and in ``log.txt`` (``[sweep] attempt N ...`` lines, a traceback on failure).
"""
from __future__ import annotations

import os
import shutil
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from softennet.config import validate
from softennet.events import ProgressEvent
from softennet.runfiles import atomic_write_json, exchange_dirs
from softennet.sweep.lease import LEASE_NAME, Lease, hostname
from softennet.sweep.marker import check_marker
from softennet.sweep.state import Attempt, Outcome, RunState, RunStatus
from softennet.sweep.store import RunStore, now_iso

ProgressHook = Callable[[], None]


@dataclass(frozen=True)
class Task:
    """What a worker needs to train one run. ``config`` is the resolved config as a plain dict with
    absolute data paths (a worker may run in another working directory or on another host)."""

    id: str
    store: str  # run store root (absolute)
    config: dict
    label: str  # display name
    lease_timeout: float = 120.0  # s: heartbeat age after which another host's lease is stale
    heartbeat_s: float = 10.0
    threads: Optional[int] = None  # CPU threads for training (None: the config's / executor's)
    progress_s: float = 1.0  # s between progress.json writes
    marker: Optional[str] = None  # nonce of the driver's store marker, checked first (marker.py)
    replace: Optional[str] = None  # retrain from scratch, replacing the run whose replace_token this is


@dataclass
class TaskResult:
    """How a task ended (see the module docstring for which fields each outcome sets)."""

    id: str
    outcome: Outcome
    attempt: Optional[int] = None
    error: Optional[str] = None
    traceback: Optional[str] = None
    log: Optional[str] = None  # path of the run's log.txt (failures)
    wall_s: Optional[float] = None
    resumed: Optional[bool] = None
    metrics: Optional[dict] = None


class LeaseLost(RuntimeError):
    """Another process took over this run's lease (it judged this one dead); stop training."""


def _log(run_dir: Path, msg: str) -> None:
    with open(run_dir / "log.txt", "a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} [sweep] {msg}\n")


class _Progress:
    """train()'s progress callback: checks the lease at every event, writes its ``train`` steps to
    ``progress.json`` now and then."""

    def __init__(self, run_dir: Path, lease, every_s: float, hook=None):
        self.path = run_dir / "progress.json"
        self.hook = hook  # in-process display refresh (inline executor)
        self.lease = lease
        self.every_s = every_s
        self.last = 0.0
        self.t0 = time.time()

    def __call__(self, event: ProgressEvent) -> None:
        if self.lease.lost:
            raise LeaseLost(f"{self.lease.path}: lease taken over by another process")
        if event.stage != "train":
            return
        now = time.time()
        if now - self.last < self.every_s and event.done != event.total:
            return
        self.last = now
        atomic_write_json(self.path, {"step": event.done, "total_steps": event.total,
                                    "epoch": event.info.get("epoch"), "pairs_per_s": event.info.get("pairs_per_s"),
                                    "time": now, "since": self.t0, "pid": os.getpid()})
        if self.hook is not None:
            self.hook()


def _open_attempt(store: RunStore, rid: str, lease: Lease) -> tuple[RunStatus, Attempt]:
    """Record a new attempt (resuming when ``checkpoints/last.pt`` exists) and log its start."""
    run_dir = store.run_dir(rid)
    status = store.read_status(rid)
    resumed = (run_dir / "checkpoints" / "last.pt").exists()
    attempt = Attempt(attempt=status.attempts + 1, pid=os.getpid(), host=hostname(), started=now_iso(),
                      resumed=resumed)
    status.open_attempt(rid, attempt, lease.info)
    store.write_status(rid, status)
    taken = (f" (took over the stale lease of pid {lease.previous.get('pid')} on {lease.previous.get('host')})"
             if lease.previous else "")
    _log(run_dir, f"attempt {attempt.attempt} pid={os.getpid()} host={hostname()} "
                  f"{'resuming from checkpoints/last.pt' if resumed else 'from scratch'}{taken}")
    return status, attempt


def _train(task: Task, run_dir: Path, lease: Lease, on_progress: Optional[ProgressHook], progress_dir: Path) -> dict:
    from softennet.training.train import train

    cfg = validate(task.config, f"run {task.id}")
    if task.threads:
        cfg.threads = int(task.threads)
    return train(cfg, run_dir, progress=_Progress(progress_dir, lease, task.progress_s, on_progress))


def _attempt(task: Task, store: RunStore, lease: Lease, on_progress: Optional[ProgressHook],
             progress_dir: Optional[Path] = None) -> TaskResult:
    """One attempt under a held lease: open it, train, close it with its outcome (``progress.json``
    goes to ``progress_dir``, default the run's folder)."""
    rid, run_dir = task.id, store.run_dir(task.id)
    status, attempt = _open_attempt(store, rid, lease)
    n = attempt.attempt
    lease.start_heartbeat(task.heartbeat_s)
    t0 = time.perf_counter()
    try:
        metrics = _train(task, run_dir, lease, on_progress, progress_dir or run_dir)
    except KeyboardInterrupt:
        status.close_attempt(Outcome.INTERRUPTED, RunState.PENDING, now_iso())
        store.write_status(rid, status)
        _log(run_dir, f"attempt {n} interrupted; rerun to resume from checkpoints/last.pt")
        return TaskResult(rid, Outcome.INTERRUPTED, attempt=n)
    except LeaseLost as exc:
        _log(run_dir, f"attempt {n} stopped: {exc}")
        return TaskResult(rid, Outcome.LOST, attempt=n, error=str(exc))
    except BaseException as exc:  # a failing variant is recorded; the sweep goes on
        tb = traceback.format_exc()
        err = f"{type(exc).__name__}: {exc}"
        status.close_attempt(Outcome.FAILED, RunState.FAILED, now_iso())
        status.error, status.traceback = err, tb
        store.write_status(rid, status)
        _log(run_dir, f"attempt {n} failed: {err}\n{tb}")
        return TaskResult(rid, Outcome.FAILED, attempt=n, error=err, traceback=tb, log=str(run_dir / "log.txt"))
    wall = time.perf_counter() - t0
    status.close_attempt(Outcome.DONE, RunState.DONE, now_iso())
    status.finished, status.wall_s = attempt.finished, round(wall, 3)
    store.write_status(rid, status)
    _log(run_dir, f"attempt {n} done in {wall:.1f} s")
    return TaskResult(rid, Outcome.DONE, attempt=n, resumed=attempt.resumed, wall_s=wall, metrics=metrics)


RERUN_DIR = ".rerun"  # <store>/.rerun/<id>/: a from-scratch rerun until it is swapped into place


def replace_token(store: RunStore, rid: str) -> str:
    """What a from-scratch rerun of ``rid`` expects to replace: the run as recorded now (done or its
    recorded state, attempts, finish time). A worker that finds another token skips the rerun: the
    run was replaced or finished meanwhile by another process."""
    status = store.read_status(rid)
    state = RunState.DONE if store.metrics(rid) is not None else status.state
    return f"{state}|{status.attempts}|{status.finished}"


def _swap_in(fresh_dir: Path, run_dir: Path, lease: Lease) -> None:
    """Put the finished rerun in ``fresh_dir`` in place of ``run_dir``, still under our lease."""
    os.link(lease.path, fresh_dir / LEASE_NAME)  # the new folder arrives holding our lease
    exchange_dirs(fresh_dir, run_dir)
    _log(run_dir, "this run directory replaced the previous one (sweep run --rerun)")
    shutil.rmtree(fresh_dir, ignore_errors=True)  # now the previous run


def _rerun(task: Task, store: RunStore, lease: Lease, on_progress: Optional[ProgressHook]) -> TaskResult:
    """Retrain ``task`` from scratch into ``.rerun/<id>`` and swap it in when it is done."""
    if replace_token(store, task.id) != task.replace:
        return TaskResult(task.id, Outcome.SKIPPED)
    fresh = RunStore(store.root / RERUN_DIR, lease_timeout=store.lease_timeout)
    fresh_dir = fresh.run_dir(task.id)
    fresh_dir.mkdir(parents=True, exist_ok=True)
    _log(fresh_dir, f"rerun from scratch of {store.run_dir(task.id)} (was {task.replace})")
    result = _attempt(task, fresh, lease, on_progress, progress_dir=store.run_dir(task.id))
    if result.outcome == Outcome.DONE:
        _swap_in(fresh_dir, store.run_dir(task.id), lease)
    return result


def run_task(task: Task, on_progress: Optional[ProgressHook] = None) -> TaskResult:
    """Claim, train (resuming when a checkpoint exists), record; never raises for a failed run.
    ``on_progress()`` is called after each progress write (in this process). The driver's store
    marker is checked before anything is read or written."""
    if task.marker is not None:
        problem = check_marker(task.store, task.marker)
        if problem is not None:
            return TaskResult(task.id, Outcome.NO_STORE, error=f"StoreNotShared: {problem}")
    store = RunStore(task.store, lease_timeout=task.lease_timeout)
    if task.replace is None and store.metrics(task.id) is not None:
        return TaskResult(task.id, Outcome.SKIPPED)
    lease = store.claim(task.id)
    if lease is None:
        return TaskResult(task.id, Outcome.BUSY)
    try:
        if task.replace is not None:
            return _rerun(task, store, lease, on_progress)
        if store.metrics(task.id) is not None:  # finished by another process between the check and the claim
            return TaskResult(task.id, Outcome.SKIPPED)
        return _attempt(task, store, lease, on_progress)
    finally:
        lease.release()


def record_crash(store: RunStore, rid: str, error: str, what: str = "worker crashed") -> bool:
    """Record a worker that died without reporting (killed, segfault), or a task that could not
    reach the store (``what`` says which, in log.txt): take its stale lease, mark the attempt
    failed. False when another live process holds the run (nothing recorded)."""
    def crashed(status: RunStatus) -> None:
        status.close_attempt(Outcome.CRASHED, RunState.FAILED, now_iso())
        status.error, status.traceback = error, None
        _log(store.run_dir(rid), f"{what}: {error}")

    return store.update_unfinished_status(rid, crashed)


def repair_done(store: RunStore, rid: str) -> bool:
    """A run whose ``metrics.json`` exists but whose status was never marked done (its process
    died between the two writes): record the open attempt as done. False when it is held. A done run
    whose process died before it released its lease (killed after its last status write) has the
    stale lease removed."""
    if store.read_status(rid).state == RunState.DONE:
        if (store.run_dir(rid) / LEASE_NAME).exists():
            stale = store.claim(rid)  # None: a live process holds it (it will release it)
            if stale is not None:
                stale.release()
        return True
    lease = store.claim(rid)
    if lease is None:
        return False
    try:
        status = store.read_status(rid)
        if store.metrics(rid) is None or status.state == RunState.DONE:
            return True
        status.close_attempt(Outcome.DONE, RunState.DONE, now_iso())
        status.id, status.finished = rid, status.finished or now_iso()
        store.write_status(rid, status)
        _log(store.run_dir(rid), "status marked done (metrics.json was written before the process died)")
        return True
    finally:
        lease.release()
