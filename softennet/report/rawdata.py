"""CSV and JSON of the raw numbers behind the tables (full precision, one line per run).

CSV columns: ``table, source, label, display, seed, id, state, data`` and one per metric of the
table; ``source`` is ``ours`` or ``paper`` (quoted from the paper, UCL 2019), so the two are never
mixed up by whoever reads the file. The JSON also carries the aggregated rows and their marks
(with each cell's 95% seed-level t interval and whether the seeds can tell it from the column's best), the
columns so ranked, and the claims' verdicts (:mod:`softennet.report.claims`).
:func:`table_from_dict` reads a table back from ``report.json``, so whatever renders a saved
report (the README block) renders what the report rendered.
"""
from __future__ import annotations

import csv
import io
import json
from typing import Any, Optional

from softennet.report.aggregate import Cell, Row, RunResult, Table, reference_rows
from softennet.report.columns import get_columns

BASE_FIELDS = ["table", "source", "label", "display", "seed", "id", "state", "data"]


def to_csv(tables: list[Table]) -> str:
    """All tables in one CSV (metric columns are the union over the tables, in first-seen order)."""
    metrics: list[str] = []
    for t in tables:
        metrics += [c.key for c in t.columns if c.key not in metrics]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=BASE_FIELDS + metrics, lineterminator="\n")
    writer.writeheader()
    for t in tables:
        for row in t.rows:
            for run in row.runs:
                line = {"table": t.name, "source": "ours", "label": row.label, "display": row.display,
                        "seed": run.seed, "id": run.id, "state": run.state, "data": t.data_label}
                for c in t.columns:
                    value = (run.metrics or {}).get(c.key) if run.usable else None
                    line[c.key] = "" if value is None else repr(float(value))
                writer.writerow(line)
        for ref in t.reference_rows:
            line = {"table": t.name, "source": "paper", "label": ref.name, "display": ref.name, "seed": "",
                    "id": "", "state": "quoted", "data": t.reference_data}
            for c in t.columns:
                cell = ref.cells[c.key]
                line[c.key] = "" if cell.mean is None else repr(cell.mean)
            writer.writerow(line)
    return buf.getvalue()


def _cell(cell: Cell) -> dict:
    return {"mean": cell.mean, "std": cell.std, "n": cell.n, "values": cell.values, "shown": cell.text,
            "shown_std": cell.std_text, "mark": cell.mark, "ci": None if cell.ci is None else list(cell.ci),
            "shown_ci": None if cell.ci_text is None else list(cell.ci_text), "same_as_best": cell.same_as_best}


def table_dict(t: Table) -> dict:
    return {
        "name": t.name,
        "title": t.title,
        "caption": t.caption,
        "data": t.data_label,
        "decimals": t.decimals,
        "columns": [{"key": c.key, "header": c.header(), "group": c.group, "direction": c.direction}
                    for c in t.columns],
        "rows": [{
            "label": r.label, "display": r.display, "paper_row": r.paper_row, "n_done": r.n_done,
            "n_total": r.n_total, "note": r.note,
            "runs": [{"id": run.id, "seed": run.seed, "state": run.state, "detail": run.detail,
                      "metrics": run.metrics if run.usable else None} for run in r.runs],
            "cells": {k: _cell(c) for k, c in r.cells.items()},
        } for r in t.rows],
        "reference": {
            "source": "SoftEnNet paper (quoted, not ranked)",
            "table": t.reference_key,
            "caption": t.reference_caption,
            "note": t.reference_note,
            "data": t.reference_data,
            "rows": [{"name": ref.name, "quoted_from_other_work": ref.quoted_other,
                      "values": {k: c.mean for k, c in ref.cells.items()}} for ref in t.reference_rows],
        },
        "rankings": t.rankings,
        "notes": t.notes,
        "warnings": t.warnings,
    }


def to_json(tables: list[Table], provenance: dict[str, Any], claims: Optional[dict] = None) -> str:
    """``report.json``: provenance, tables and (``claims``: :func:`softennet.report.claims.claims_section`)
    the top-level ``claims``, ``claims_not_evaluated`` and ``statistics``."""
    data = {"provenance": provenance, "tables": [table_dict(t) for t in tables], **(claims or {})}
    return json.dumps(data, indent=2, sort_keys=False, default=str) + "\n"


def _cell_from(d: dict) -> Cell:
    def pair(v):
        return None if v is None else tuple(v)

    return Cell(mean=d.get("mean"), std=d.get("std"), n=d.get("n", 0), values=list(d.get("values") or []),
                text=d.get("shown"), std_text=d.get("shown_std"), mark=d.get("mark"), ci=pair(d.get("ci")),
                ci_text=pair(d.get("shown_ci")), same_as_best=bool(d.get("same_as_best", False)))


def _row_from(d: dict) -> Row:
    runs = [RunResult(d["label"], d["display"], run["seed"], run["id"], run["state"], run.get("metrics"),
                      d.get("paper_row"), run.get("detail", "")) for run in d["runs"]]
    return Row(d["label"], d["display"], d.get("paper_row"), runs, {k: _cell_from(c) for k, c in d["cells"].items()},
               d.get("note"))


def table_from_dict(d: dict) -> Table:
    """The :class:`Table` of one entry of ``report.json``'s ``tables`` (the inverse of :func:`table_dict`;
    keys a report written before them lacks get their defaults)."""
    columns = get_columns([c["key"] for c in d["columns"]], where=f"report.json table {d.get('name')!r}: columns")
    ref = d.get("reference") or {}
    decimals = d.get("decimals", 3)
    quoted = [dict(row["values"], name=row["name"], quoted=row.get("quoted_from_other_work", False))
              for row in ref.get("rows", [])]
    return Table(name=d["name"], title=d.get("title", d["name"]), caption=d.get("caption", ""), columns=columns,
                 rows=[_row_from(r) for r in d["rows"]], data_label=d.get("data", ""),
                 reference_rows=reference_rows({"rows": quoted}, columns, decimals) if quoted else [],
                 reference_key=ref.get("table"), reference_caption=ref.get("caption", ""),
                 reference_note=ref.get("note", ""), reference_data=ref.get("data", "UCL 2019"),
                 notes=list(d.get("notes") or []), warnings=list(d.get("warnings") or []), decimals=decimals,
                 rankings=dict(d.get("rankings") or {}))
