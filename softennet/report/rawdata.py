"""CSV and JSON of the raw numbers behind the tables (full precision, one line per run).

CSV columns: ``table, source, label, display, seed, id, state, data`` and one per metric of the
table; ``source`` is ``ours`` or ``paper`` (quoted from the paper, UCL 2019), so the two are never
mixed up by whoever reads the file. The JSON also carries the aggregated rows and their marks.
"""
from __future__ import annotations

import csv
import io
import json
from typing import Any

from softennet.report.aggregate import Cell, Table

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
            "shown_std": cell.std_text, "mark": cell.mark}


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
            "data": t.reference_data,
            "rows": [{"name": ref.name, "quoted_from_other_work": ref.quoted_other,
                      "values": {k: c.mean for k, c in ref.cells.items()}} for ref in t.reference_rows],
        },
        "notes": t.notes,
        "warnings": t.warnings,
    }


def to_json(tables: list[Table], provenance: dict[str, Any]) -> str:
    return json.dumps({"provenance": provenance, "tables": [table_dict(t) for t in tables]},
                      indent=2, sort_keys=False, default=str) + "\n"
