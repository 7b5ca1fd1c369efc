"""Train what is missing: schedule a sweep's runs onto an executor, retry failures, report.

:func:`plan_runs` decides what one ``sweep run`` trains: every distinct run (by id) of the given
sweeps that is not ``done``, plus, with ``rerun``, done runs that are stale (``stale``), failed runs
(``failed``: from scratch instead of resuming) or every run with a folder (``all``), each retrained
from scratch and swapped into place when it finishes (see :mod:`softennet.sweep.worker`). Done
runs that are stale but not rerun are reused and counted.

:func:`run_sweeps` (a :class:`Scheduler`, one method per event) waits for the runs another live
process is training (taking them over if that process dies) and submits the rest to the executor
as slots free up, each after its dependency. A failed run is retried up to its sweep's ``retries``
times in this invocation; the others continue regardless. Ctrl-C stops the workers cleanly (each
records ``interrupted`` and releases its lease) and leaves resumable state. Before submitting
anything the scheduler writes its marker into the store (:mod:`softennet.sweep.marker`), which
every task checks first.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from softennet.config import Config, config_hash, to_dict
from softennet.errors import UserError
from softennet.sweep import deps
from softennet.sweep.executors import Executor
from softennet.sweep.marker import remove_marker, write_marker
from softennet.sweep.progress import SweepDisplay
from softennet.sweep.spec import SweepSpec, Variant, unique_variants
from softennet.sweep.stale import StaleChecker, Staleness
from softennet.sweep.state import Outcome, RunState
from softennet.sweep.store import RunStore
from softennet.sweep.worker import Task, TaskResult, record_crash, repair_done, replace_token

RERUN_CHOICES = ("stale", "failed", "all")


@dataclass
class RunSummary:
    total: int
    already_done: list[str] = field(default_factory=list)
    trained: list[str] = field(default_factory=list)  # finished by this invocation
    by_others: list[str] = field(default_factory=list)  # finished meanwhile by another process
    failed: dict[str, TaskResult] = field(default_factory=dict)  # id -> last failing result
    blocked: dict[str, str] = field(default_factory=dict)  # id -> why it could not start (its dependency)
    stale: list[str] = field(default_factory=list)  # done but stale, reused (not rerun)
    replaced: list[str] = field(default_factory=list)  # retrained from scratch in place of an older run
    interrupted: bool = False
    wall_s: float = 0.0

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.failed or self.blocked else 0

    def to_dict(self) -> dict:
        return {"total": self.total, "already_done": self.already_done, "trained": self.trained,
                "by_others": self.by_others, "failed": {k: {"error": v.error, "log": v.log}
                                                        for k, v in self.failed.items()},
                "blocked": self.blocked, "stale": self.stale, "replaced": self.replaced,
                "interrupted": self.interrupted, "wall_s": round(self.wall_s, 3), "exit_code": self.exit_code}


@dataclass
class RunPlan:
    """What one ``sweep run`` does (:func:`plan_runs`): ``queue`` the runs to train, in order;
    ``replace`` id -> :func:`~softennet.sweep.worker.replace_token` of those retrained from scratch;
    ``already_done`` the ids kept; ``stale`` id -> :class:`Staleness` of every stale done run."""

    queue: list[Variant] = field(default_factory=list)
    replace: dict[str, str] = field(default_factory=dict)
    already_done: list[str] = field(default_factory=list)
    stale: dict[str, Staleness] = field(default_factory=dict)


def _check_rerun(rerun) -> frozenset:
    bad = [r for r in rerun if r not in RERUN_CHOICES]
    if bad:
        raise UserError(f"--rerun: unknown choice {bad[0]!r}: expected one of {', '.join(RERUN_CHOICES)}")
    return frozenset(rerun)


def plan_runs(specs: list[SweepSpec], store: RunStore, rerun=(), checker: Optional[StaleChecker] = None) -> RunPlan:
    """Decide what to train (see the module docstring); reads the store, writes nothing."""
    rerun = _check_rerun(rerun)
    checker = checker or StaleChecker()
    plan = RunPlan()
    for v in unique_variants(specs):
        state = store.state(v.id)
        stale = checker.check(store.run_dir(v.id), v.config.data) if state == RunState.DONE else None
        if stale is not None:
            plan.stale[v.id] = stale
        fresh = ((stale is not None and "stale" in rerun) or (state == RunState.FAILED and "failed" in rerun)
                 or ("all" in rerun and state != RunState.RUNNING and store.run_dir(v.id).is_dir()))
        if fresh:
            plan.replace[v.id] = replace_token(store, v.id)
            plan.queue.append(v)
        elif state == RunState.DONE:
            plan.already_done.append(v.id)
        else:
            plan.queue.append(v)
    return plan


def make_task(v: Variant, store: RunStore, heartbeat_s: float = 10.0, marker: Optional[str] = None,
              replace: Optional[str] = None) -> Task:
    """The task a worker runs for variant ``v`` (see :func:`config_task`)."""
    return config_task(v.config, store, v.label, heartbeat_s, run_id=v.id, marker=marker, replace=replace)


def config_task(cfg: Config, store: RunStore, label: str, heartbeat_s: float = 10.0,
                run_id: Optional[str] = None, marker: Optional[str] = None, replace: Optional[str] = None) -> Task:
    """The task that trains ``cfg`` into ``store`` under ``run_id`` (default its content id,
    :func:`~softennet.config.config_hash`). Paths become absolute: a worker (a Ray
    task above all) may run in another working directory. ``data.root``/``cache_dir`` are not part of the id.
    ``marker``: the driver's store marker; ``replace``: retrain from scratch (see the worker)."""
    config = to_dict(cfg)
    for key in ("root", "cache_dir"):
        if config["data"].get(key):
            config["data"][key] = str(Path(config["data"][key]).expanduser().resolve())
    deps.task_config(config, store)  # where the run that gives its lumen labels is
    return Task(id=run_id or config_hash(cfg), store=str(store.root.resolve()), config=config, label=label,
                lease_timeout=store.lease_timeout, heartbeat_s=heartbeat_s, threads=cfg.threads,
                marker=marker, replace=replace)


class Scheduler:
    """One ``sweep run``: the queue of runs to train, what is in flight, and one method per event.

    :meth:`run` loops: :meth:`submit_ready` fills the executor's free slots from the queue, the
    executor's results go to :meth:`on_result` (which dispatches on the outcome), the display is
    refreshed by :meth:`on_progress`, and Ctrl-C ends in :meth:`on_interrupt`. Which queued run may
    start is :meth:`ready`'s decision (the place for rules such as "after its dependencies").
    """

    def __init__(self, specs: list[SweepSpec], store: RunStore, executor: Executor, retries: Optional[int] = None,
                 display: Optional[SweepDisplay] = None, poll_s: float = 1.0, heartbeat_s: float = 10.0,
                 plan: Optional[RunPlan] = None):
        self.store, self.executor, self.display = store, executor, display
        self.poll_s, self.heartbeat_s = poll_s, heartbeat_s
        self.plan = plan if plan is not None else plan_runs(specs, store)
        self.marker: Optional[str] = None  # nonce of this invocation's store marker
        self.variants = unique_variants(specs)
        self.allowed = _allowed_retries(specs, retries)  # id -> retries after a failure
        self.names = {v.id: v.label for v in self.variants}
        self.summary = RunSummary(total=len(self.variants))
        self.queue: list[Variant] = []
        self.attempts: dict[str, int] = {}  # id -> attempts submitted by this invocation
        self.in_flight: dict[str, Variant] = {}
        self.started: dict[str, float] = {}  # id -> time.time() of its submission
        self.durations: list[float] = []  # s, of the runs trained by this invocation
        self._handlers = {Outcome.DONE: self._on_done, Outcome.SKIPPED: self._on_skipped,
                          Outcome.BUSY: self._on_busy, Outcome.LOST: self._on_busy,
                          Outcome.INTERRUPTED: self._on_interrupted,
                          Outcome.FAILED: self._on_failed, Outcome.CRASHED: self._on_failed,
                          Outcome.NO_STORE: self._on_failed}
        store.register(specs)

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> RunSummary:
        """Train every run that is not done; return what happened."""
        t0 = time.time()
        self.marker = write_marker(self.store.root)
        self.start()
        try:
            while self.queue or self.in_flight:
                self.submit_ready()
                timeout = self.poll_s if self.in_flight else min(self.poll_s, 1.0)
                for result in self.executor.wait(timeout, on_progress=self.on_progress):
                    self.on_result(result)
                if self.summary.interrupted:
                    raise KeyboardInterrupt
                self.on_progress()
        except KeyboardInterrupt:
            self.on_interrupt()
        else:
            self.executor.shutdown(interrupt=False)
        finally:
            remove_marker(self.store.root, self.marker)
            self.summary.wall_s = time.time() - t0
            if self.display is not None:
                self.display.stop(self.snapshot())
        for rid in self.summary.trained:
            self.summary.failed.pop(rid, None)
        return self.summary

    def start(self) -> None:
        """Queue the plan's runs (closing the status of done ones left open)."""
        for rid in self.plan.already_done:
            self.summary.already_done.append(rid)
            repair_done(self.store, rid)
        self.summary.stale = [rid for rid in self.plan.stale if rid not in self.plan.replace]
        self.queue = list(self.plan.queue)
        if self.display is not None:
            self.display.start(self.snapshot())

    # -- events --------------------------------------------------------------------------------
    def ready(self, v: Variant) -> bool:
        """Whether queued ``v`` may start now; a run finished meanwhile elsewhere leaves the queue
        (a rerun waits only while another live process holds the run)."""
        if v.id in self.plan.replace:
            return self.store.lease(v.id) is None and self._dependency_ready(v)
        state = self.store.state(v.id)
        if state == RunState.DONE:
            self.queue.remove(v)
            self.summary.by_others.append(v.id)
            return False
        if state == RunState.RUNNING:  # a live process elsewhere holds it: wait (take over if it dies)
            return False
        return self._dependency_ready(v)

    def _dependency_ready(self, v: Variant) -> bool:
        """After its dependency (:func:`softennet.sweep.deps.gate`): wait for it, or block ``v``."""
        verdict = deps.gate(v, self.store, {q.id for q in self.queue} | set(self.in_flight), self.names)
        if verdict is None:
            return True
        if verdict != deps.WAIT:
            self.queue.remove(v)
            self.summary.blocked[v.id] = verdict
            deps.record_blocked(self.store, v.id, verdict)
            self._event(f"BLOCK  {v.label} ({v.id}): {verdict}")
        return False

    def submit_ready(self) -> None:
        """Submit queued runs that are ready, in queue order, while the executor has free slots."""
        for v in list(self.queue):
            if len(self.in_flight) >= self.executor.slots:
                break
            if self.ready(v):
                self.submit(v)

    def submit(self, v: Variant) -> None:
        self.queue.remove(v)
        self.attempts[v.id] = self.attempts.get(v.id, 0) + 1
        self.in_flight[v.id] = v
        self.started[v.id] = time.time()
        replace = self.plan.replace.get(v.id)
        self.executor.submit(make_task(v, self.store, self.heartbeat_s, marker=self.marker, replace=replace))
        self._event(f"{'rerun' if replace else 'start'}  {v.label} ({v.id})")

    def on_result(self, result: TaskResult) -> None:
        """A task ended: hand it to the handler of its outcome."""
        v = self.in_flight.pop(result.id)
        self._event(self._handlers[result.outcome](v, result))

    def on_progress(self) -> None:
        """Refresh the display (also called by an executor while a run trains in this process)."""
        if self.display is not None:
            self.display.update(self.snapshot())

    def on_interrupt(self) -> None:
        """Ctrl-C / SIGTERM: stop the workers (their state stays resumable), keep what finished."""
        self.summary.interrupted = True
        self._event("interrupted: stopping workers (their state stays resumable)")
        for result in self.executor.shutdown(interrupt=True):
            if result.outcome == Outcome.DONE:
                self.summary.trained.append(result.id)

    # -- one handler per outcome; each returns the line for the display --------------------------
    def _on_done(self, v: Variant, result: TaskResult) -> str:
        took = time.time() - self.started[v.id]
        self.summary.trained.append(v.id)
        replaced = v.id in self.plan.replace
        if replaced:
            self.summary.replaced.append(v.id)
        self.summary.failed.pop(v.id, None)
        self.durations.append(took)
        return f"done   {v.label} ({v.id}) in {took:.1f} s" + (" (replaced the old run)" if replaced else "")

    def _on_skipped(self, v: Variant, result: TaskResult) -> str:
        self.summary.by_others.append(v.id)
        return f"skip   {v.label} ({v.id}): finished by another process"

    def _on_busy(self, v: Variant, result: TaskResult) -> str:
        self.attempts[v.id] -= 1
        self.queue.append(v)  # held by another process: wait for it
        return f"wait   {v.label} ({v.id}): trained by another process"

    def _on_interrupted(self, v: Variant, result: TaskResult) -> str:
        self.summary.interrupted = True
        return f"stop   {v.label} ({v.id}): interrupted (resumable)"

    def _on_failed(self, v: Variant, result: TaskResult) -> str:
        if result.outcome in (Outcome.CRASHED, Outcome.NO_STORE):  # the worker could not record it
            what = "worker crashed" if result.outcome == Outcome.CRASHED else "task could not see the run store"
            record_crash(self.store, v.id, result.error or what, what=what)
            result.log = str(self.store.run_dir(v.id) / "log.txt")
        self.summary.failed[v.id] = result
        again = self.attempts[v.id] <= self.allowed.get(v.id, 0)
        if again:
            self.queue.append(v)
        return (f"FAIL   {v.label} ({v.id}): {result.error}"
                + (f"; retry {self.attempts[v.id]}/{self.allowed[v.id]}" if again else ""))

    # -- display -------------------------------------------------------------------------------
    def _event(self, msg: str) -> None:
        if self.display is not None:
            self.display.event(msg)

    def snapshot(self) -> dict:
        """What the display shows (see :mod:`softennet.sweep.progress`)."""
        waiting = [v.id for v in self.queue if self.store.state(v.id) == RunState.RUNNING]
        s = self.summary
        return {"total": s.total, "done": len(s.already_done) + len(s.trained) + len(s.by_others),
                "running": list(self.in_flight), "elsewhere": waiting, "failed": list(s.failed),
                "pending": len(self.queue) - len(waiting), "names": self.names, "started": self.started,
                "durations": self.durations, "slots": self.executor.slots, "store": self.store}


def _allowed_retries(specs: list[SweepSpec], retries: Optional[int]) -> dict[str, int]:
    """Retries per run id: ``retries`` when given, else the most that any sweep holding it allows."""
    allowed: dict[str, int] = {}
    for spec in specs:
        for v in spec.variants:
            allowed[v.id] = max(allowed.get(v.id, 0), spec.retries if retries is None else retries)
    return allowed


def run_sweeps(specs: list[SweepSpec], store: RunStore, executor: Executor, retries: Optional[int] = None,
               display: Optional[SweepDisplay] = None, poll_s: float = 1.0, heartbeat_s: float = 10.0,
               plan: Optional[RunPlan] = None) -> RunSummary:
    """Train ``plan`` (default: :func:`plan_runs` without reruns: every run of ``specs`` that is not
    done); return what happened (see :class:`Scheduler`)."""
    return Scheduler(specs, store, executor, retries=retries, display=display, poll_s=poll_s,
                     heartbeat_s=heartbeat_s, plan=plan).run()
