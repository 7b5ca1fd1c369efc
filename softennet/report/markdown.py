"""Markdown rendering of an aggregated :class:`~softennet.report.aggregate.Table` (for the README).

Bold is ``**x**``, second best ``<ins>x</ins>`` (GitHub renders it underlined); footnotes are
superscript digits after the variant name; a dash is a missing or not-applicable value.
"""
from __future__ import annotations

from softennet.report.aggregate import Cell, Table

_SUPERSCRIPT = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")
QUOTED_MARK = "‡"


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
        return f"**{text}**"
    if cell.mark == "second":
        return f"<ins>{text}</ins>"
    return text


def legend(table: Table) -> list[str]:
    """Plain sentences explaining the table (shared by the Markdown and HTML renderers)."""
    parts = []
    if table.has_std or table.show_n:
        parts.append("Values are the mean ± sample standard deviation (n − 1) over n seeds")
    else:
        parts.append("Values are from one run per variant")
    parts[-1] += f", rounded to {table.decimals} decimals."
    parts.append("Best of our runs in bold, second best underlined, ranked on the shown (rounded) values, "
                 "so equal values share the mark.")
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
