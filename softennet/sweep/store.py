"""The run store: one directory per run id, their states, and the index of sweep labels.

Layout (``root`` is ``runs/`` by default)::

    root/index.json          {sweep name: {label (or label@seed=N): run id}}
    root/<id>/status.json    RunStatus (state.py): {"id", "state", "attempts", "lease", "started",
                              "finished", "error", "traceback", "wall_s", "history": [{attempt,
                              pid, host, started, finished, outcome, resumed}]}
    root/<id>/lease.json     present while a process holds the run (see lease.py)
    root/<id>/progress.json  latest step of the run in training (for progress displays)
    root/<id>/...            what train() writes: config.yaml, metrics.json(l), checkpoints/, log.txt, env.json, tb/
    root/.trash/             runs being deleted (:meth:`RunStore.remove`); names starting with a dot are no runs

States (:class:`~softennet.sweep.state.RunState`), computed from the files (so they are right even
after a crash): ``done`` when ``metrics.json`` exists (every file here is written atomically, so a corrupt one was
damaged from outside: reading it raises :class:`~softennet.runfiles.CorruptFileError` naming it); else ``running`` while a live process holds the
lease; else ``failed`` when the last attempt failed; else ``blocked`` when the scheduler recorded
that its dependency failed (``sweep/deps.py``); else ``pending`` (never started, interrupted,
or its holder died: resumable from its checkpoint).

Only the lease holder writes ``status.json``; the index is updated under an ``flock``. A run is
deleted only under its lease: renamed into ``.trash/`` (atomic: readers see the whole run or none),
its index entries dropped, then the trash copy removed.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Union

from softennet.errors import UserError
from softennet.runfiles import atomic_write_json, read_json
from softennet.sweep.lease import DEFAULT_TIMEOUT_S, Lease, is_stale, read_lease
from softennet.sweep.state import RunState, RunStatus

DEFAULT_ROOT = "runs"  # the store of commands given no sweep and no --store (relative to the working directory)
TRASH = ".trash"


class RunStore:
    """A folder of run directories keyed by variant id."""

    def __init__(self, root: Union[str, Path], lease_timeout: float = DEFAULT_TIMEOUT_S):
        self.root = Path(root)
        self.lease_timeout = lease_timeout

    # -- status updates ----------------------------------------------------------------------
    def update_unfinished_status(self, id: str, change: Callable[[RunStatus], None]) -> bool:
        """Under the run's lease (taken when free or stale), apply ``change`` to the ``status.json``
        of run ``id`` and write it, unless the run is done meanwhile. False when another live
        process holds the run (nothing recorded)."""
        lease = self.claim(id)
        if lease is None:
            return False
        try:
            if self.metrics(id) is None:
                status = self.read_status(id)
                change(status)
                status.id = id
                self.write_status(id, status)
            return True
        finally:
            lease.release()

    # -- reading -----------------------------------------------------------------------------
    def run_dir(self, id: str) -> Path:
        return self.root / id

    def metrics(self, id: str) -> Optional[dict]:
        """Final test metrics (``metrics.json`` parsed), or None when the run is not done."""
        return read_json(self.run_dir(id) / "metrics.json", "final test metrics")

    def lease(self, id: str) -> Optional[dict]:
        """The live lease of the run, or None (no lease, or a stale one)."""
        info = read_lease(self.run_dir(id))
        if info is None or is_stale(info, self.lease_timeout):
            return None
        return info

    def read_status(self, id: str) -> RunStatus:
        """``status.json`` as written (a fresh :class:`RunStatus` when missing); a corrupt file or an
        unknown state, outcome or key is a :class:`~softennet.errors.DataError` naming the file."""
        path = self.run_dir(id) / "status.json"
        data = read_json(path, "run status")
        return RunStatus() if data is None else RunStatus.from_json(data, path)

    def state(self, id: str) -> RunState:
        """The run's state from its files (see the module docstring); new states get their rule here."""
        if self.metrics(id) is not None:
            return RunState.DONE
        if self.lease(id) is not None:
            return RunState.RUNNING
        recorded = self.read_status(id).state
        if recorded in (RunState.FAILED, RunState.BLOCKED):
            return recorded
        return RunState.PENDING

    def run_status(self, id: str) -> RunStatus:
        """``status.json`` with ``state`` recomputed from the files and ``lease`` the live lease."""
        st = self.read_status(id)
        st.state = self.state(id)
        st.lease = self.lease(id)
        return st

    def status(self, id: str) -> dict:
        """:meth:`run_status` as JSON (what ``sweep status --json`` shows), plus ``run_dir``."""
        return {**self.run_status(id).to_json(), "run_dir": str(self.run_dir(id))}

    def progress(self, id: str) -> Optional[dict]:
        return read_json(self.run_dir(id) / "progress.json", "run progress")

    def exists(self) -> bool:
        return self.root.is_dir()

    def require(self, hint: str = "") -> None:
        """Raise :class:`~softennet.errors.UserError` when the store folder does not exist (only
        ``sweep run`` creates one); ``hint`` says where the path came from."""
        if not self.exists():
            raise UserError(f"{self.root}: run store does not exist{f' ({hint})' if hint else ''}; "
                            "`softennet sweep run` creates it, or pass --store to read another one")

    def ids(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))

    # -- writing (lease holder only) ---------------------------------------------------------
    def write_status(self, id: str, status: RunStatus) -> None:
        atomic_write_json(self.run_dir(id) / "status.json", status.to_json())

    def claim(self, id: str) -> Optional[Lease]:
        """Take the run's lease (free or stale), or None when a live process holds it."""
        return Lease.claim(self.run_dir(id), timeout=self.lease_timeout)

    # -- index -------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _index_lock(self) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".index.lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def index(self) -> dict:
        """``{sweep name: {label: id}}`` of every sweep registered with this store."""
        return read_json(self.root / "index.json", "run index") or {}

    def register(self, specs) -> dict:
        """Record which labels of these sweeps point to which ids, under each sweep's ``index_name``
        (its name, or ``name[key=value,...]`` for ``--set``): replacing its entry, or adding to it when
        ``--only`` / ``--seeds`` left runs out (``spec.partial``)."""
        with self._index_lock():
            index = self.index()
            for spec in specs:
                rows = {v.key: v.id for v in spec.variants}
                name = spec.index_name
                index[name] = {**index.get(name, {}), **rows} if spec.partial else rows
            atomic_write_json(self.root / "index.json", index)
        return index

    def labels(self, id: str) -> list[str]:
        """``sweep:label`` names that point to ``id`` in the index."""
        return [f"{sweep}:{label}" for sweep, rows in sorted(self.index().items())
                for label, rid in rows.items() if rid == id]

    def forget(self, ids: Iterable[str]) -> dict:
        """Drop the index entries that point to ``ids`` (a sweep left without entries goes too)."""
        gone = set(ids)
        with self._index_lock():
            old = self.index()
            index = {sweep: {label: rid for label, rid in rows.items() if rid not in gone}
                     for sweep, rows in old.items()}
            index = {sweep: rows for sweep, rows in index.items() if rows}
            if index != old:
                atomic_write_json(self.root / "index.json", index)
        return index

    # -- deleting ----------------------------------------------------------------------------
    def remove(self, id: str) -> Optional[dict]:
        """Delete run ``id`` under its lease (see the module docstring); None when it is gone (or was
        never there), else the live lease of the process that holds it (nothing is touched)."""
        run_dir = self.run_dir(id)
        self._empty_trash()
        if not run_dir.is_dir():
            self.forget([id])
            return None
        lease = self.claim(id)
        if lease is None:
            return self.lease(id) or {"pid": None, "host": None}
        try:
            trash = self.root / TRASH / f"{id}.{uuid.uuid4().hex[:8]}"
            trash.parent.mkdir(exist_ok=True)
            os.rename(run_dir, trash)
            self.forget([id])
            shutil.rmtree(trash)
        finally:
            lease.release()  # its file went with the folder: this only stops the lease object
        return None

    def _empty_trash(self) -> None:
        """Finish deletions a process left half done (several removers may do this at once)."""
        trash = self.root / TRASH
        if trash.is_dir():
            for entry in trash.iterdir():
                shutil.rmtree(entry, ignore_errors=True)


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
