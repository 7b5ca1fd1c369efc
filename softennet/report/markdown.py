"""Markdown rendering of an aggregated :class:`~softennet.report.aggregate.Table` and of the
claims' verdicts (for ``report.md`` and the README).

Bold is ``**x**``, second best ``<ins>x</ins>`` (GitHub renders it underlined), :data:`SAME_MARK`
after a value the seeds cannot tell from the column's best; a cell's 95% CI goes on a second
line (``<br><sub>[low, high]</sub>``); footnotes are superscript digits after the variant name; a
dash is a missing or not-applicable value.
"""
from __future__ import annotations

from typing import Mapping

from softennet.report.aggregate import Cell, Table
from softennet.report.claims import HEADERS, NUMERIC, claim_cells, claims_legend, skipped_cells, verdict_counts

_SUPERSCRIPT = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")
QUOTED_MARK = "‡"
SAME_MARK = "†"  # the seed-level t interval cannot tell the row from the column's best


def paper_table_name(key) -> str:
    """``"table1"`` -> ``"Table I"`` (the paper's numbering)."""
    roman = {"table1": "Table I", "table2": "Table II", "table3": "Table III"}
    return roman.get(key or "", key or "the paper")


def superscript(number: int) -> str:
    return str(number).translate(_SUPERSCRIPT)


def escape(text: str) -> str:
    """Escape what would break a Markdown table cell or start emphasis."""
    for ch in ("\\", "|", "*", "_", "`"):
        text = text.replace(ch, "\\" + ch)
    return text


def cell_text(cell: Cell) -> str:
    if cell.text is None:
        return "-"
    text = cell.text if cell.std_text is None else f"{cell.text} ± {cell.std_text}"
    if cell.mark == "best":
        text = f"**{text}**"
    elif cell.mark == "second":
        text = f"<ins>{text}</ins>"
    if cell.same_as_best:
        text += SAME_MARK
    if cell.ci_text is not None:
        text += f"<br><sub>[{cell.ci_text[0]}, {cell.ci_text[1]}]</sub>"
    return text


def ci_sentence() -> str:
    """What the second line of a cell is."""
    return ("Under a mean over several seeds: its 95% confidence interval, Student t over the seeds (n − 1 "
            "degrees of freedom).")


def same_mark_sentence() -> str:
    """What :data:`SAME_MARK` means (after the symbol)."""
    return ("the seeds cannot tell this row from the column's best (the one with the best unrounded mean, "
            "always a bold row): the 95% t interval of their per-seed paired difference contains 0, or there "
            "is none (one shared seed).")


def legend(table: Table) -> list[str]:
    """Plain sentences explaining the table (shared by the Markdown and HTML renderers)."""
    parts = []
    if table.has_std or table.show_n:
        parts.append("Values are the mean ± sample standard deviation (n − 1) over n seeds")
    else:
        parts.append("Values are from one run per variant")
    parts[-1] += f", rounded to {table.decimals} decimals."
    if table.has_ci:
        parts.append(ci_sentence())
    parts.append("Best of our runs in bold, second best underlined, ranked on the shown (rounded) values, "
                 "so equal values share the mark.")
    if table.rankings:
        parts.append(f"{SAME_MARK} {same_mark_sentence()}")
    if table.reference_rows:
        key = paper_table_name(table.reference_key)
        parts.append(f"Rows marked (paper) are quoted from the SoftEnNet paper ({key}), measured there on "
                     f"{table.reference_data} synthetic data, not on our data, and are not ranked.")
        if any(r.quoted_other for r in table.reference_rows):
            parts.append(f"{QUOTED_MARK} the paper itself quotes this row from another publication.")
        if table.reference_note:
            parts.append(f"Note on the paper's numbers: {table.reference_note.rstrip('.')}.")
    parts.append("- : not applicable or not available.")
    return parts


def render_table(table: Table) -> str:
    """The Markdown of one table: heading, caption, the table, its footnotes and legend."""
    cols = table.columns
    head = ["Model", "Data"] + (["n"] if table.show_n else []) + [c.header() for c in cols]
    align = [":--", ":--"] + (["--:"] if table.show_n else []) + ["--:"] * len(cols)
    lines = [f"### {escape(table.title)}", ""]
    if table.caption:
        lines += [escape(table.caption), ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join(align) + "|")
    for row in table.rows:
        name = escape(row.display) + (superscript(row.note) if row.note else "")
        cells = [name, escape(table.data_label or "ours")]
        if table.show_n:
            cells.append(row.n_text())
        cells += [cell_text(row.cells[c.key]) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    for ref in table.reference_rows:
        name = f"{escape(ref.name)} (paper{QUOTED_MARK if ref.quoted_other else ''})"
        cells = [name, f"{escape(table.reference_data)}, quoted"]
        if table.show_n:
            cells.append("")
        cells += [cell_text(ref.cells[c.key]) for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for i, note in enumerate(table.notes, 1):
        lines.append(f"{superscript(i)} {escape(note)}  ")
    lines.append(" ".join(escape(p) for p in legend(table)))
    return "\n".join(lines) + "\n"


def render_claims(section: Mapping, heading: str = "###") -> str:
    """The Markdown of the claims' verdicts (``section``: report.json's ``claims``,
    ``claims_not_evaluated`` and ``statistics``): a heading, a table, its legend."""
    records, skipped = section.get("claims") or [], section.get("claims_not_evaluated") or []
    lines = [f"{heading} Claims", ""]
    if not records and not skipped:
        return "\n".join(lines + ["No claims are declared in the sweeps of this report.", ""])
    if records:
        lines += [f"{len(records)} comparisons: {verdict_counts(records)}.", ""]
    lines.append("| " + " | ".join(HEADERS) + " |")
    lines.append("|" + "|".join("--:" if h in NUMERIC else ":--" for h in HEADERS) + "|")
    previous = None
    for cells in [claim_cells(r) for r in records] + [skipped_cells(r) for r in skipped]:
        shown = list(cells)
        if (cells[0], cells[1]) == previous:  # the claim's name once per group of its comparisons
            shown[0] = shown[1] = ""
        previous = (cells[0], cells[1])
        lines.append("| " + " | ".join(escape(c) for c in shown) + " |")
    lines += ["", " ".join(escape(p) for p in claims_legend(section))]
    return "\n".join(lines) + "\n"
