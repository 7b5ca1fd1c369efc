"""Aggregate runs into a paper-style table: one row per variant, mean ± std over seeds, ranks.

Plain data in, plain data out: :func:`aggregate_table` takes :class:`RunResult` records (one per
run: label, display, seed, id, state, metrics) and returns a :class:`Table` that every renderer
(Markdown, LaTeX, HTML, CSV, JSON) formats without recomputing anything.

Rules (docs/method.md#paper-tables):
- runs sharing a ``label`` are the seeds of one variant; the row shows the mean over the finished
  seeds and, with two or more, the sample standard deviation (n - 1) and n;
- values are rounded to ``decimals`` (3, as in the paper) and ranked on the *displayed* value, so
  rows that display the same number share the mark; best is bold, second best underlined (dense
  ranking: several rows can share "best", the next distinct value is "second"). Rounding keeps the
  order, so the row with the best unrounded mean, which :mod:`softennet.report.table_marks`
  compares the others with, is always a bold one;
- a column is ranked only when at least two of our rows have a value in it;
- rows quoted from the paper (:class:`ReferenceRow`) are shown beside ours and never ranked;
- a variant with unfinished or missing seeds gets a footnote and a warning, never dropped; a
  variant with no finished seed shows dashes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Optional

from softennet.errors import UserError
from softennet.report.columns import Column, get_columns
from softennet.sweep.state import RunState

DONE = RunState.DONE
MISSING = "missing"  # no run directory: the report's one state beyond the store's
STATES = (*RunState, MISSING)


class IncompleteRunsError(UserError):
    """``--strict`` and some runs are missing or unfinished; the message lists them."""


class MissingRunWarning(UserWarning):
    """A run of the report is missing or unfinished: its row shows a dash and a footnote."""


@dataclass(frozen=True)
class RunResult:
    """One run as the report sees it. ``state`` is one of :data:`STATES` (``missing``: no run
    directory); ``metrics`` is the final test metrics dict (``None`` unless finished)."""

    label: str
    display: str
    seed: int
    id: str
    state: str
    metrics: Optional[dict] = None
    paper_row: Optional[str] = None
    detail: str = ""  # why it is not usable (e.g. the error of a failed run), shown in the footnote

    @property
    def usable(self) -> bool:
        return self.state == DONE and self.metrics is not None


@dataclass
class Cell:
    """One table cell. ``text`` is the rounded mean (or ``None`` for a dash); ``std_text`` the
    rounded sample std when n >= 2; ``mark`` is ``"best"``, ``"second"`` or ``None``.

    Set from the runs' per-frame metrics (:mod:`softennet.report.table_marks`), when every seed of
    the row has them: ``ci`` (n >= 2) the 95% t interval of the mean over seeds and ``ci_text`` its
    rounded ends; ``same_as_best`` when the seeds cannot tell the row from the column's best."""

    mean: Optional[float] = None
    std: Optional[float] = None
    n: int = 0
    values: list = field(default_factory=list)
    text: Optional[str] = None
    std_text: Optional[str] = None
    mark: Optional[str] = None
    ci: Optional[tuple[float, float]] = None
    ci_text: Optional[tuple[str, str]] = None
    same_as_best: bool = False


@dataclass
class Row:
    label: str
    display: str
    paper_row: Optional[str]
    runs: list[RunResult]
    cells: dict[str, Cell]
    note: Optional[int] = None  # footnote number (1-based) when some seeds are missing or unfinished

    @property
    def n_done(self) -> int:
        return sum(r.usable for r in self.runs)

    @property
    def n_total(self) -> int:
        return len(self.runs)

    @property
    def complete(self) -> bool:
        return self.n_done == self.n_total

    def n_text(self) -> str:
        return str(self.n_total) if self.complete else f"{self.n_done}/{self.n_total}"


@dataclass
class ReferenceRow:
    """A row quoted from the paper (never ranked). ``quoted_other``: the paper itself quotes it
    from another publication."""

    name: str
    cells: dict[str, Cell]
    quoted_other: bool = False


@dataclass
class Table:
    name: str
    title: str
    caption: str
    columns: list[Column]
    rows: list[Row]
    data_label: str = ""  # short name of our data set, e.g. "phantom"
    reference_rows: list[ReferenceRow] = field(default_factory=list)
    reference_key: Optional[str] = None
    reference_caption: str = ""
    reference_note: str = ""  # the reference file's ``note`` on that table, shown under it
    reference_data: str = "UCL 2019"
    notes: list[str] = field(default_factory=list)  # footnote texts, notes[i] is number i + 1
    warnings: list[str] = field(default_factory=list)
    decimals: int = 3
    # metric -> {"best": label, "indistinguishable": [labels], "untested": [labels]}: the columns the
    # seed-level statistics ranked (softennet.report.table_marks); empty without per-frame metrics
    rankings: dict[str, dict] = field(default_factory=dict)

    @property
    def show_n(self) -> bool:
        """The n column appears when some variant has (or should have) several seeds."""
        return any(r.n_total > 1 for r in self.rows)

    @property
    def has_std(self) -> bool:
        return any(c.std_text is not None for r in self.rows for c in r.cells.values())

    @property
    def has_ci(self) -> bool:
        return any(c.ci_text is not None for r in self.rows for c in r.cells.values())

    @property
    def incomplete(self) -> list[RunResult]:
        return [run for row in self.rows for run in row.runs if not run.usable]


def format_value(value: float, decimals: int = 3) -> str:
    """Round half-even on the binary value (Python's format), e.g. 0.1454 -> ``"0.145"``."""
    if not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if text == "-0." + "0" * decimals else text


def sample_std(values: list[float]) -> Optional[float]:
    """Sample standard deviation (n - 1); ``None`` for fewer than two values."""
    n = len(values)
    if n < 2:
        return None
    mean = sum(values) / n
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))


def _make_cell(values: list[float], decimals: int) -> Cell:
    if not values:
        return Cell()
    mean = sum(values) / len(values)
    std = sample_std(values)
    return Cell(
        mean=mean,
        std=std,
        n=len(values),
        values=list(values),
        text=format_value(mean, decimals),
        std_text=None if std is None else format_value(std, decimals),
    )


def _metric_value(run: RunResult, key: str) -> Optional[float]:
    value = run.metrics.get(key) if run.metrics else None
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"run {run.id} ({run.label}, seed {run.seed}): metric {key!r} is {value!r}, expected a number")
    return float(value)


def rank_cells(cells: list[Cell], direction: Optional[str]) -> None:
    """Mark the best (``"best"``) and second-best (``"second"``) cells in place, comparing the
    displayed (rounded) text so that equal displays share a mark. Needs two or more values."""
    shown = [c for c in cells if c.text is not None and c.text not in ("nan", "inf", "-inf")]
    if direction is None or len(shown) < 2:
        return
    distinct = sorted({Decimal(c.text) for c in shown}, reverse=(direction == "max"))
    best = distinct[0]
    second = distinct[1] if len(distinct) > 1 else None
    for c in shown:
        value = Decimal(c.text)
        c.mark = "best" if value == best else ("second" if value == second else None)


def _state_phrase(run: RunResult) -> str:
    if run.state == "missing":
        what = "has no run in the store"
    elif run.state == DONE:
        what = "is marked done but has no metrics.json"
    elif run.state == "failed":
        what = "failed"
    elif run.state == "running":
        what = "is still running"
    else:
        what = f"is {run.state}"
    detail = f" ({run.detail})" if run.detail else ""
    return f"seed {run.seed} (run {run.id}) {what}{detail}"


def group_runs(runs: list[RunResult]) -> list[list[RunResult]]:
    """Group runs by label, in order of first appearance; seeds within a label sorted."""
    groups: dict[str, list[RunResult]] = {}
    for run in runs:
        if run.state not in STATES:
            raise UserError(f"run {run.id} ({run.label}): unknown state {run.state!r}; expected one of {', '.join(STATES)}")
        groups.setdefault(run.label, []).append(run)
    out = []
    for label, members in groups.items():
        seeds = [r.seed for r in members]
        if len(set(seeds)) != len(seeds):
            raise UserError(f"variant {label!r}: seed listed twice ({seeds}); each seed is one run")
        displays = {r.display for r in members}
        if len(displays) > 1:
            raise UserError(f"variant {label!r}: its seeds disagree on the display name ({sorted(displays)})")
        out.append(sorted(members, key=lambda r: r.seed))
    return out


def reference_rows(reference: Optional[dict], columns: list[Column], decimals: int = 3) -> list[ReferenceRow]:
    """Rows of one table of ``paper_tables.yaml`` (a dict with ``rows``), restricted to ``columns``."""
    if not reference:
        return []
    out = []
    for i, entry in enumerate(reference.get("rows", [])):
        if not isinstance(entry, dict) or "name" not in entry:
            raise UserError(f"paper reference row {i}: expected a mapping with a 'name', got {entry!r}")
        cells = {}
        for col in columns:
            value = entry.get(col.key)
            cells[col.key] = _make_cell([] if value is None else [float(value)], decimals)
        out.append(ReferenceRow(str(entry["name"]), cells, bool(entry.get("quoted", False))))
    return out


def aggregate_table(
    name: str,
    runs: list[RunResult],
    columns,
    *,
    title: str = "",
    caption: str = "",
    data_label: str = "",
    reference: Optional[dict] = None,
    reference_key: Optional[str] = None,
    decimals: int = 3,
) -> Table:
    """Build one :class:`Table` from plain run records.

    ``columns``: metric names (see :mod:`softennet.report.columns`); ``reference``: one table of
    ``paper_tables.yaml`` (dict with ``rows``) shown as quoted rows, or ``None``.
    """
    cols = get_columns(columns, where=f"report {name}: columns")
    table = Table(
        name=name,
        title=title or name,
        caption=caption,
        columns=cols,
        rows=[],
        data_label=data_label,
        reference_key=reference_key,
        reference_caption=str((reference or {}).get("caption", "")),
        reference_note=str((reference or {}).get("note", "")),
        decimals=decimals,
    )
    for members in group_runs(runs):
        usable = [r for r in members if r.usable]
        cells = {}
        for col in cols:
            values = [v for v in (_metric_value(r, col.key) for r in usable) if v is not None]
            cells[col.key] = _make_cell(values, decimals)
        first = members[0]
        row = Row(first.label, first.display, first.paper_row, members, cells)
        if not row.complete:
            bad = [r for r in members if not r.usable]
            phrases = "; ".join(_state_phrase(r) for r in bad)
            if usable:
                text = (f"{row.n_done} of {row.n_total} seeds finished, the values are over those: {phrases}")
            else:
                text = f"no finished run: {phrases}"
            table.notes.append(text)
            row.note = len(table.notes)
            table.warnings.append(f"{name}: {first.display}: {text}")
        table.rows.append(row)
    for col in cols:
        rank_cells([row.cells[col.key] for row in table.rows], col.direction)
    table.reference_rows = reference_rows(reference, cols, decimals)
    return table


def check_strict(tables: list[Table]) -> None:
    """Raise :class:`IncompleteRunsError` listing every missing or unfinished run."""
    bad = [w for t in tables for w in t.warnings]
    if bad:
        raise IncompleteRunsError(
            "--strict: some runs are missing or unfinished (train them with `softennet sweep run`):\n  "
            + "\n  ".join(bad))
