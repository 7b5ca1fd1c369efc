"""Train one variant under its lease: what every executor runs, in whatever process it runs.

``run_task(task) -> result``. ``task`` is plain data (picklable, JSON-able)::

    {"id": run id, "store": store root, "config": resolved config dict, "label": display name,
     "lease_timeout": s, "heartbeat_s": s, "threads": int | None, "progress_s": s}

``result``: ``{"id", "outcome", ...}`` with outcome one of
``done`` (trained now; ``metrics``, ``wall_s``, ``attempt``, ``resumed``), ``skipped`` (was already
done), ``busy`` (another live process holds the lease), ``failed`` (``error``, ``traceback``),
``interrupted`` (Ctrl-C / SIGTERM; resumable) or ``lost`` (the lease was taken over).

Every attempt is recorded in ``status.json`` (``attempts``, ``history``) and in ``log.txt``
(``[sweep] attempt N ...`` lines, a traceback on failure).
"""
from __future__ import annotations

import os
import time
import traceback
from pathlib import Path
from typing import Any

from softennet.sweep.lease import hostname
from softennet.sweep.store import RunStore, now_iso


class LeaseLost(RuntimeError):
    """Another process took over this run's lease (it judged this one dead); stop training."""


def _log(run_dir: Path, msg: str) -> None:
    with open(run_dir / "log.txt", "a") as fh:
        fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} [sweep] {msg}\n")


def _write_progress(path: Path, data: dict) -> None:
    # ephemeral display data: an atomic rename, no fsync
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    import json

    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


class _Progress:
    """train()'s progress callback: writes ``progress.json`` now and then, checks the lease."""

    def __init__(self, run_dir: Path, lease, every_s: float, hook=None):
        self.path = run_dir / "progress.json"
        self.hook = hook  # in-process display refresh (inline executor)
        self.lease = lease
        self.every_s = every_s
        self.last = 0.0
        self.t0 = time.time()

    def __call__(self, event: dict) -> None:
        if self.lease.lost:
            raise LeaseLost(f"{self.lease.path}: lease taken over by another process")
        now = time.time()
        if now - self.last < self.every_s and event.get("step") != event.get("total_steps"):
            return
        self.last = now
        _write_progress(self.path, {"step": event.get("step"), "total_steps": event.get("total_steps"),
                                    "epoch": event.get("epoch"), "pairs_per_s": event.get("pairs_per_s"),
                                    "time": now, "since": self.t0, "pid": os.getpid()})
        if self.hook is not None:
            self.hook()


def _finish_attempt(status: dict, outcome: str, **fields: Any) -> dict:
    status["history"][-1].update({"finished": now_iso(), "outcome": outcome})
    status.update(fields)
    status["lease"] = None
    return status


def run_task(task: dict, on_progress=None) -> dict:
    """Claim, train (resuming when a checkpoint exists), record; never raises for a failed run.
    ``on_progress()`` is called after each progress write (in this process)."""
    from softennet.config import validate

    store = RunStore(task["store"], lease_timeout=task.get("lease_timeout", 120.0))
    rid = task["id"]
    run_dir = store.run_dir(rid)
    if store.metrics(rid) is not None:
        return {"id": rid, "outcome": "skipped"}
    lease = store.claim(rid)
    if lease is None:
        return {"id": rid, "outcome": "busy"}
    try:
        if store.metrics(rid) is not None:  # finished by another process between the check and the claim
            return {"id": rid, "outcome": "skipped"}
        status = store.read_status(rid)
        history = status.get("history", [])
        for h in history:
            if h.get("outcome") is None:
                h["outcome"] = "lost"  # its process died without recording anything
                h["finished"] = None
        resumed = (run_dir / "checkpoints" / "last.pt").exists()
        attempt = int(status.get("attempts", 0)) + 1
        history.append({"attempt": attempt, "pid": os.getpid(), "host": hostname(), "started": now_iso(),
                        "finished": None, "outcome": None, "resumed": resumed})
        status.update({"id": rid, "state": "running", "attempts": attempt, "lease": lease.info,
                       "started": history[0]["started"], "finished": None, "error": None, "traceback": None,
                       "history": history})
        store.write_status(rid, status)
        lease.start_heartbeat(task.get("heartbeat_s", 10.0))
        _log(run_dir, f"attempt {attempt} pid={os.getpid()} host={hostname()} "
                      f"{'resuming from checkpoints/last.pt' if resumed else 'from scratch'}"
                      + (f" (took over the stale lease of pid {lease.previous.get('pid')} on "
                         f"{lease.previous.get('host')})" if lease.previous else ""))
        t0 = time.perf_counter()
        try:
            cfg = validate(task["config"], f"run {rid}")
            if task.get("threads"):
                cfg.threads = int(task["threads"])
            from softennet.train import train

            metrics = train(cfg, run_dir, progress=_Progress(run_dir, lease, task.get("progress_s", 1.0), on_progress))
        except KeyboardInterrupt:
            store.write_status(rid, _finish_attempt(status, "interrupted", state="pending"))
            _log(run_dir, f"attempt {attempt} interrupted; rerun to resume from checkpoints/last.pt")
            return {"id": rid, "outcome": "interrupted", "attempt": attempt}
        except LeaseLost as exc:
            _log(run_dir, f"attempt {attempt} stopped: {exc}")
            return {"id": rid, "outcome": "lost", "attempt": attempt, "error": str(exc)}
        except BaseException as exc:  # a failing variant is recorded; the sweep goes on
            tb = traceback.format_exc()
            err = f"{type(exc).__name__}: {exc}"
            store.write_status(rid, _finish_attempt(status, "failed", state="failed", error=err, traceback=tb))
            _log(run_dir, f"attempt {attempt} failed: {err}\n{tb}")
            return {"id": rid, "outcome": "failed", "attempt": attempt, "error": err, "traceback": tb,
                    "log": str(run_dir / "log.txt")}
        wall = time.perf_counter() - t0
        store.write_status(rid, _finish_attempt(status, "done", state="done", finished=now_iso(),
                                                wall_s=round(wall, 3)))
        _log(run_dir, f"attempt {attempt} done in {wall:.1f} s")
        return {"id": rid, "outcome": "done", "attempt": attempt, "resumed": resumed, "wall_s": wall,
                "metrics": metrics}
    finally:
        lease.release()


def record_crash(store: RunStore, rid: str, error: str) -> bool:
    """Record a worker that died without reporting (killed, segfault): take its stale lease, mark
    the attempt failed. False when another live process holds the run (nothing recorded)."""
    lease = store.claim(rid)
    if lease is None:
        return False
    try:
        if store.metrics(rid) is not None:
            return True
        status = store.read_status(rid)
        history = status.get("history", [])
        if history and history[-1].get("outcome") is None:
            history[-1].update({"outcome": "crashed", "finished": now_iso()})
        status.update({"id": rid, "state": "failed", "error": error, "traceback": None, "lease": None,
                       "history": history})
        store.write_status(rid, status)
        run_dir = store.run_dir(rid)
        run_dir.mkdir(parents=True, exist_ok=True)
        _log(run_dir, f"worker crashed: {error}")
        return True
    finally:
        lease.release()


def repair_done(store: RunStore, rid: str) -> bool:
    """A run whose ``metrics.json`` exists but whose status was never marked done (its process
    died between the two writes): record the open attempt as done. False when it is held."""
    if store.read_status(rid).get("state") == "done":
        return True
    lease = store.claim(rid)
    if lease is None:
        return False
    try:
        status = store.read_status(rid)
        if store.metrics(rid) is None or status.get("state") == "done":
            return True
        history = status.get("history", [])
        if history and history[-1].get("outcome") is None:
            history[-1].update({"outcome": "done", "finished": now_iso()})
        status.update({"id": rid, "state": "done", "lease": None, "history": history,
                       "finished": status.get("finished") or now_iso()})
        store.write_status(rid, status)
        _log(store.run_dir(rid), "status marked done (metrics.json was written before the process died)")
        return True
    finally:
        lease.release()
