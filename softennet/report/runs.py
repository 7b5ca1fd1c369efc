"""Read what a run directory holds (the run directory of docs/INTERFACES.md#run-store-runs), for the report; never writes.

``status.json`` gives the state; ``metrics.json`` (final test metrics, written last by training)
the numbers; ``metrics.jsonl`` the training history; ``env.json`` the commit and device.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from softennet.errors import DataError
from softennet.report.aggregate import RunResult
from softennet.runfiles import read_json
from softennet.sweep.state import RunState, RunStatus


def run_state(run_dir: Path, store=None) -> tuple[str, str]:
    """(state, detail) of a run directory.

    ``missing`` when it does not exist; ``done`` when ``metrics.json`` exists (a corrupt one is a
    :class:`DataError` naming it, never a silent "pending"); otherwise the sweep layer's
    ``RunStore.state`` when a ``store`` is given (live lease -> running, last attempt failed ->
    failed, else pending), or the ``state`` recorded in ``status.json``.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return "missing", ""
    if (run_dir / "metrics.json").is_file():
        read_json(run_dir / "metrics.json", "final test metrics")
        return "done", ""
    status = read_json(run_dir / "status.json", "run status") or {}
    if store is not None:
        state = store.state(run_dir.name)
    else:
        state = RunStatus.from_json(status, run_dir / "status.json").state  # unknown: a DataError naming it
        if state == RunState.DONE:
            raise DataError(f"{run_dir / 'status.json'}: state 'done' without metrics.json, "
                            "expected pending, running or failed")
    detail = ""
    if state == "failed" and status.get("error"):
        detail = str(status["error"]).strip().splitlines()[-1][:200]
    elif state == "pending" and not status:
        detail = "not started"
    return state, detail


def read_run(run_dir: Path, *, label: str, display: str, seed: int, run_id: str,
             paper_row: Optional[str] = None, store=None) -> RunResult:
    """One :class:`RunResult` from a run directory (metrics only when the run is done)."""
    run_dir = Path(run_dir)
    state, detail = run_state(run_dir, store)
    metrics = read_json(run_dir / "metrics.json", "final test metrics") if state == "done" else None
    return RunResult(label=label, display=display, seed=int(seed), id=run_id, state=state,
                     metrics=metrics, paper_row=paper_row, detail=detail)


def read_history(run_dir: Path) -> list[dict]:
    """The records of ``metrics.jsonl`` (training and evaluation lines), in order.

    A truncated last line (a crash mid-write) is skipped; a bad line elsewhere is a :class:`DataError`.
    """
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return []
    lines = path.read_text().splitlines()
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines):
                break
            raise DataError(f"{path}: line {i} is not valid JSON ({exc})") from None
        if not isinstance(record, dict):
            raise DataError(f"{path}: line {i}: expected a JSON object")
        out.append(record)
    return out


def read_env(run_dir: Path) -> dict:
    """``env.json`` of a run (empty dict when absent)."""
    return read_json(Path(run_dir) / "env.json", "run environment record") or {}
