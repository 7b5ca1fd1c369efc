"""Rows built from stale runs (trained by other code or data than the current one): a footnote on
the row and a report warning; ``--strict`` fails on them. One hook, called by :func:`build_report`
once the tables are built; staleness itself is :mod:`softennet.sweep.stale`'s."""
from __future__ import annotations

from typing import Optional

from softennet.report.aggregate import IncompleteRunsError, Row, Table
from softennet.sweep.stale import StaleChecker

RERUN_HINT = "`softennet sweep run --rerun stale` retrains them"


def _add_note(table: Table, row: Row, text: str) -> None:
    if row.note is None:
        table.notes.append(text)
        row.note = len(table.notes)
    else:  # the row's footnote on missing seeds gets this too
        table.notes[row.note - 1] += f"; {text}"


def mark_stale(tables: list[Table], located_by_table: list[list], checker: Optional[StaleChecker] = None) -> dict:
    """Footnote every row whose finished runs include stale ones; returns ``{run id: Staleness}``
    of the stale runs shown. ``located_by_table``: per table, its (variant, run dir) pairs."""
    checker = checker or StaleChecker()
    found = {}
    for table, located in zip(tables, located_by_table):
        where = {v.id: (v, run_dir) for v, run_dir in located}
        for row in table.rows:
            phrases = []
            for run in row.runs:
                if not run.usable or run.id not in where:
                    continue
                variant, run_dir = where[run.id]
                stale = found.get(run.id) or checker.check(run_dir, variant.config.data)
                if stale is not None:
                    found[run.id] = stale
                    phrases.append(f"seed {run.seed} (run {run.id}): {stale.short}")
            if phrases:
                _add_note(table, row, "built from stale runs, " + "; ".join(phrases) + f" ({RERUN_HINT})")
    return found


def stale_warnings(tables: list[Table], stale: dict) -> list[str]:
    """One warning per table row built from a stale run."""
    out = []
    for table in tables:
        for row in table.rows:
            ids = [r.id for r in row.runs if r.id in stale]
            if ids:
                out.append(f"{table.name}: {row.display}: built from stale runs "
                           + ", ".join(f"{rid} ({stale[rid].short})" for rid in ids))
    return out


def check_not_stale(warnings: list[str]) -> None:
    """``--strict``: raise :class:`IncompleteRunsError` listing the rows built from stale runs."""
    if warnings:
        raise IncompleteRunsError(f"--strict: some rows are built from stale runs ({RERUN_HINT}):\n  "
                                  + "\n  ".join(warnings))
