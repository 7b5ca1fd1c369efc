"""Train what is missing: schedule a sweep's runs onto an executor, retry failures, report.

:func:`run_sweeps` takes the distinct runs (by id) of the given sweeps, skips the ``done`` ones,
waits for the ones another live process is training (taking them over if that process dies), and
submits the rest to the executor as slots free up. A failed run is retried up to its sweep's
``retries`` times in this invocation; the others continue regardless. Ctrl-C stops the workers
cleanly (each records ``interrupted`` and releases its lease) and leaves resumable state.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from softennet.config import to_dict
from softennet.errors import UserError
from softennet.sweep.spec import SweepSpec, Variant, unique_variants
from softennet.sweep.store import RunStore
from softennet.sweep.worker import record_crash, repair_done


@dataclass
class RunSummary:
    total: int
    already_done: list[str] = field(default_factory=list)
    trained: list[str] = field(default_factory=list)  # finished by this invocation
    by_others: list[str] = field(default_factory=list)  # finished meanwhile by another process
    failed: dict[str, dict] = field(default_factory=dict)  # id -> last failing result
    interrupted: bool = False
    wall_s: float = 0.0

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.failed else 0

    def to_dict(self) -> dict:
        return {"total": self.total, "already_done": self.already_done, "trained": self.trained,
                "by_others": self.by_others, "failed": {k: {"error": v.get("error"), "log": v.get("log")}
                                                        for k, v in self.failed.items()},
                "interrupted": self.interrupted, "wall_s": round(self.wall_s, 3), "exit_code": self.exit_code}


def preflight(specs: list[SweepSpec]) -> None:
    """Refuse to start when a variant's data folder is unset or missing (nothing is launched)."""
    problems = []
    for spec in specs:
        for v in spec.variants:
            data = v.config.data
            if data.root is None and data.dataset != "phantom":
                env = [var for key, var in spec.unset_env if key.endswith("data.root")]
                hint = f"set {env[0]} or pass --data-root" if env else "set data.root or pass --data-root"
                problems.append(f"{spec.path}: {v.label}: data.root: not set for dataset {data.dataset} ({hint})")
            elif data.root is not None and not Path(data.root).is_dir():
                problems.append(f"{spec.path}: {v.label}: data.root: folder does not exist: {data.root}")
    if problems:
        unique = list(dict.fromkeys(problems))
        raise UserError("\n".join(unique[:10]) + (f"\n... and {len(unique) - 10} more" if len(unique) > 10 else ""))


def make_task(v: Variant, store: RunStore, heartbeat_s: float = 10.0) -> dict:
    """The plain-data task a worker runs. Paths become absolute: a worker (a Ray task above all)
    may run in another working directory. ``data.root``/``cache_dir`` are not part of the id."""
    config = to_dict(v.config)
    for key in ("root", "cache_dir"):
        if config["data"].get(key):
            config["data"][key] = str(Path(config["data"][key]).expanduser().resolve())
    return {"id": v.id, "store": str(store.root.resolve()), "config": config, "label": v.label,
            "lease_timeout": store.lease_timeout, "heartbeat_s": heartbeat_s, "threads": v.config.threads}


def run_sweeps(specs: list[SweepSpec], store: RunStore, executor, retries: Optional[int] = None,
               display=None, poll_s: float = 1.0, heartbeat_s: float = 10.0) -> RunSummary:
    """Train every run of ``specs`` that is not done; return what happened."""
    t0 = time.time()
    variants = unique_variants(specs)
    allowed = {}
    for spec in specs:
        for v in spec.variants:
            allowed[v.id] = max(allowed.get(v.id, 0), spec.retries if retries is None else retries)
    store.register(specs)
    summary = RunSummary(total=len(variants))
    queue: list[Variant] = []
    for v in variants:
        if store.state(v.id) == "done":
            summary.already_done.append(v.id)
            repair_done(store, v.id)
        else:
            queue.append(v)
    names = {v.id: v.label for v in variants}
    attempts: dict[str, int] = {}
    in_flight: dict[str, Variant] = {}
    started: dict[str, float] = {}
    durations: list[float] = []

    def snapshot() -> dict:
        waiting = [v.id for v in queue if store.state(v.id) == "running"]
        return {"total": summary.total, "done": len(summary.already_done) + len(summary.trained) + len(summary.by_others),
                "running": list(in_flight), "elsewhere": waiting, "failed": list(summary.failed),
                "pending": len(queue) - len(waiting), "names": names, "started": started,
                "durations": durations, "slots": executor.slots, "store": store}

    if display is not None:
        display.start(snapshot())
        if hasattr(executor, "on_progress"):
            executor.on_progress = lambda: display.update(snapshot())
    try:
        while queue or in_flight:
            for v in list(queue):
                if len(in_flight) >= executor.slots:
                    break
                state = store.state(v.id)
                if state == "done":
                    queue.remove(v)
                    summary.by_others.append(v.id)
                    continue
                if state == "running":
                    continue  # a live process elsewhere holds it: wait (take over if it dies)
                queue.remove(v)
                attempts[v.id] = attempts.get(v.id, 0) + 1
                in_flight[v.id] = v
                started[v.id] = time.time()
                executor.submit(make_task(v, store, heartbeat_s))
                if display is not None:
                    display.event(f"start  {v.label} ({v.id})")
            for result in executor.wait(poll_s if in_flight else min(poll_s, 1.0)):
                rid = result["id"]
                v = in_flight.pop(rid)
                outcome = result["outcome"]
                if outcome == "done":
                    summary.trained.append(rid)
                    summary.failed.pop(rid, None)
                    durations.append(time.time() - started[rid])
                    msg = f"done   {v.label} ({rid}) in {time.time() - started[rid]:.1f} s"
                elif outcome == "skipped":
                    summary.by_others.append(rid)
                    msg = f"skip   {v.label} ({rid}): finished by another process"
                elif outcome in ("busy", "lost"):
                    attempts[rid] -= 1
                    queue.append(v)  # held by another process: wait for it
                    msg = f"wait   {v.label} ({rid}): trained by another process"
                elif outcome == "interrupted":
                    summary.interrupted = True
                    msg = f"stop   {v.label} ({rid}): interrupted (resumable)"
                else:  # failed or crashed
                    if outcome == "crashed":
                        record_crash(store, rid, result.get("error", "worker crashed"))
                        result["log"] = str(store.run_dir(rid) / "log.txt")
                    summary.failed[rid] = result
                    again = attempts[rid] <= allowed.get(rid, 0)
                    if again:
                        queue.append(v)
                    msg = (f"FAIL   {v.label} ({rid}): {result.get('error')}"
                           + (f"; retry {attempts[rid]}/{allowed[rid]}" if again else ""))
                if display is not None:
                    display.event(msg)
            if summary.interrupted:
                raise KeyboardInterrupt
            if display is not None:
                display.update(snapshot())
    except KeyboardInterrupt:
        summary.interrupted = True
        if display is not None:
            display.event("interrupted: stopping workers (their state stays resumable)")
        for result in executor.shutdown(interrupt=True) or []:
            if result.get("outcome") == "done":
                summary.trained.append(result["id"])
    else:
        executor.shutdown(interrupt=False)
    finally:
        summary.wall_s = time.time() - t0
        if display is not None:
            display.stop(snapshot())
    for rid in summary.trained:
        summary.failed.pop(rid, None)
    return summary
