"""Typed sweep state: what a run is (:class:`RunState`), how an attempt ended (:class:`Outcome`),
and ``status.json`` as one dataclass (:class:`RunStatus`, with one :class:`Attempt` per try).

``status.json`` is written only through :meth:`RunStatus.to_json` and read only through
:meth:`RunStatus.from_json`, which names the file and the key for anything it does not know (an
unknown state, outcome or key), instead of guessing. Both enums are ``str`` enums: they compare equal
to their values and serialise as plain strings, so the files read the same as before they were typed.

Extending: a new run state (say one for a finished run whose code changed, or one whose dependency
failed) is a member of :class:`RunState` plus the rule that computes it in
``RunStore.state``; a new outcome is a member of :class:`Outcome` plus its handler in the
scheduler's ``Scheduler.on_result`` table. Torch-free.
"""
from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Optional, Union

from softennet.errors import DataError


class RunState(enum.StrEnum):
    """The state of a run, computed from its files by ``RunStore.state`` (also recorded in
    ``status.json`` by the process that last held the run). Listed in the order the ``sweep plan``
    and ``sweep status`` summaries count them."""

    DONE = "done"  # metrics.json exists and parses
    RUNNING = "running"  # a live process holds the lease
    FAILED = "failed"  # the last attempt failed (or its worker crashed)
    BLOCKED = "blocked"  # its dependency failed or cannot finish: not started (status.json says why)
    PENDING = "pending"  # never started, interrupted, or its holder died: resumable from its checkpoint


class Outcome(enum.StrEnum):
    """How one task (one attempt at a run) ended: a worker's :class:`~softennet.sweep.worker.TaskResult`
    and the ``outcome`` of an :class:`Attempt` in ``status.json``."""

    DONE = "done"  # trained now
    SKIPPED = "skipped"  # was already done: nothing run
    BUSY = "busy"  # another live process holds the lease: nothing run
    LOST = "lost"  # the lease was taken over (its holder was judged dead); in history: the process died
    INTERRUPTED = "interrupted"  # Ctrl-C / SIGTERM: resumable
    FAILED = "failed"  # training raised; error and traceback recorded
    CRASHED = "crashed"  # the worker process died without reporting (killed, segfault)
    NO_STORE = "no_store"  # the task's node does not see the driver's run store (marker.py): nothing run


def _enum(kind: type[enum.StrEnum], value: Any, source: str, key: str) -> Any:
    try:
        return kind(value)
    except ValueError:
        expected = ", ".join(m.value for m in kind)
        raise DataError(f"{source}: {key}: unknown {kind.__name__} {value!r}: expected one of {expected}") from None


def _check_keys(data: Any, cls: type, source: str, where: str) -> dict:
    if not isinstance(data, dict):
        raise DataError(f"{source}: {where or '<root>'}: expected a JSON object, got {type(data).__name__}")
    known = [f.name for f in fields(cls)]
    unknown = [k for k in data if k not in known]
    if unknown:
        raise DataError(f"{source}: {where + '.' if where else ''}{unknown[0]}: unknown key: "
                        f"expected one of {', '.join(known)}")
    return data


@dataclass
class Attempt:
    """One try at a run: who ran it, when, and how it ended (``outcome`` None while it is open)."""

    attempt: int
    pid: Optional[int] = None
    host: Optional[str] = None
    started: Optional[str] = None  # ISO 8601 local time with offset
    finished: Optional[str] = None
    outcome: Optional[Outcome] = None
    resumed: bool = False  # started from checkpoints/last.pt

    @classmethod
    def from_json(cls, data: Any, source: str, where: str) -> "Attempt":
        data = _check_keys(data, cls, source, where)
        if "attempt" not in data:
            raise DataError(f"{source}: {where}.attempt: missing: expected the attempt number")
        outcome = data.get("outcome")
        return cls(**{**data, "outcome": None if outcome is None else _enum(Outcome, outcome, source,
                                                                              f"{where}.outcome")})


@dataclass
class RunStatus:
    """``status.json`` of one run (see the store's module docstring for who writes it and when)."""

    id: Optional[str] = None
    state: RunState = RunState.PENDING
    attempts: int = 0
    lease: Optional[dict] = None  # the lease.json content of the holder while it runs, else None
    started: Optional[str] = None  # first attempt's start
    finished: Optional[str] = None  # when it was done
    error: Optional[str] = None  # "Type: message" of the last failure
    traceback: Optional[str] = None
    wall_s: Optional[float] = None  # training time of the attempt that finished it, s
    history: list[Attempt] = field(default_factory=list)

    def to_json(self) -> dict:
        """The ``status.json`` content (plain JSON types; the enums are strings)."""
        return asdict(self)

    @classmethod
    def from_json(cls, data: Any, source: Union[str, Any] = "status.json") -> "RunStatus":
        """Parse ``status.json`` content; :class:`DataError` naming ``source`` (the file) and the key
        for an unknown key, state or outcome."""
        source = str(source)
        data = _check_keys(data, cls, source, "")
        history = data.get("history") or []
        if not isinstance(history, list):
            raise DataError(f"{source}: history: expected a list of attempts, got {type(history).__name__}")
        return cls(**{**data, "state": _enum(RunState, data.get("state", RunState.PENDING), source, "state"),
                      "attempts": int(data.get("attempts") or 0),
                      "history": [Attempt.from_json(h, source, f"history[{i}]") for i, h in enumerate(history)]})

    # -- the transitions the worker records ------------------------------------------------------
    def open_attempt(self, id: str, attempt: Attempt, lease: dict) -> None:
        """Start ``attempt``: attempts left open by a process that died become ``lost``."""
        for old in self.history:
            if old.outcome is None:
                old.outcome, old.finished = Outcome.LOST, None
        self.history.append(attempt)
        self.id, self.state, self.attempts, self.lease = id, RunState.RUNNING, attempt.attempt, lease
        self.started, self.finished, self.error, self.traceback = self.history[0].started, None, None, None

    def close_attempt(self, outcome: Outcome, state: RunState, when: str) -> None:
        """End the open (last) attempt with ``outcome`` and put the run in ``state``; no lease."""
        if self.history and self.history[-1].outcome is None:
            self.history[-1].outcome, self.history[-1].finished = outcome, when
        self.state, self.lease = state, None
