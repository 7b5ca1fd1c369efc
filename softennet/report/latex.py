r"""LaTeX rendering (booktabs) of an aggregated :class:`~softennet.report.aggregate.Table`.

Grouped headers like the paper's Table I (``Depth`` over the depth metrics, ``Semantic`` over the
IoUs), ``\textbf`` for the best, ``\underline`` for the second best, ``\textsuperscript`` footnotes.
Needs ``\usepackage{booktabs}``.
"""
from __future__ import annotations

from softennet.report.aggregate import Cell, Table

_SPECIALS = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "±": r"$\pm$",
    "→": r"$\rightarrow$",
    "−": "-",
    "α": r"$\alpha$",
    "δ": r"$\delta$",
    "↓": r"$\downarrow$",
    "↑": r"$\uparrow$",
    "×": r"$\times$",
    "²": r"$^2$",
    "³": r"$^3$",
}


def escape(text: str) -> str:
    """Escape LaTeX special characters in plain text."""
    return "".join(_SPECIALS.get(ch, ch) for ch in text)


def cell_text(cell: Cell) -> str:
    if cell.text is None:
        return "-"
    text = cell.text if cell.std_text is None else f"{cell.text}\\,$\\pm$\\,{cell.std_text}"
    if cell.mark == "best":
        return f"\\textbf{{{text}}}"
    if cell.mark == "second":
        return f"\\underline{{{text}}}"
    return text


def _groups(table: Table, first: int) -> list[tuple[str, int, int]]:
    """Runs of consecutive columns with the same group: (group, first column, last column), 1-based."""
    out: list[tuple[str, int, int]] = []
    for i, col in enumerate(table.columns):
        idx = first + i
        if out and out[-1][0] == col.group:
            out[-1] = (col.group, out[-1][1], idx)
        else:
            out.append((col.group, idx, idx))
    return out


def render_table(table: Table, label_prefix: str = "tab:") -> str:
    """A complete ``table`` environment for one table."""
    cols = table.columns
    lead = 3 if table.show_n else 2
    ncols = lead + len(cols)
    spec = "ll" + ("r" if table.show_n else "") + "r" * len(cols)
    caption = table.title + (f". {table.caption}" if table.caption else "")
    out = [
        r"\begin{table}[t]",
        r"\centering",
        f"\\caption{{{escape(caption)}}}",
        f"\\label{{{label_prefix}{table.name}}}",
        f"\\begin{{tabular}}{{{spec}}}",
        r"\toprule",
    ]
    groups = _groups(table, lead + 1)
    if any(g for g, _, _ in groups):
        head = [""] * lead
        rules = []
        for group, a, b in groups:
            head.append(f"\\multicolumn{{{b - a + 1}}}{{c}}{{{escape(group)}}}" if group else "")
            if group:
                rules.append(f"\\cmidrule(lr){{{a}-{b}}}")
        out.append(" & ".join(head) + r" \\")
        out.append(" ".join(rules))
    head = ["Model", "Data"] + (["n"] if table.show_n else []) + [c.latex_header() for c in cols]
    out.append(" & ".join(head) + r" \\")
    out.append(r"\midrule")
    for row in table.rows:
        name = escape(row.display) + (f"\\textsuperscript{{{row.note}}}" if row.note else "")
        cells = [name, escape(table.data_label or "ours")]
        if table.show_n:
            cells.append(row.n_text())
        cells += [cell_text(row.cells[c.key]) for c in cols]
        out.append(" & ".join(cells) + r" \\")
    if table.reference_rows:
        out.append(r"\midrule")
        out.append(f"\\multicolumn{{{ncols}}}{{l}}{{\\textit{{Quoted from the paper ({escape(table.reference_data)}"
                   f" synthetic data), not ranked}}}} \\\\")
        for ref in table.reference_rows:
            mark = r"\textsuperscript{\ddag}" if ref.quoted_other else ""
            cells = [escape(ref.name) + mark, f"{escape(table.reference_data)}"]
            if table.show_n:
                cells.append("")
            cells += [cell_text(ref.cells[c.key]) for c in cols]
            out.append(" & ".join(cells) + r" \\")
    out.append(r"\bottomrule")
    out.append(r"\end{tabular}")
    notes = [f"\\textsuperscript{{{i}}}~{escape(n)}" for i, n in enumerate(table.notes, 1)]
    if any(r.quoted_other for r in table.reference_rows):
        notes.append(r"\textsuperscript{\ddag}~quoted by the paper from another publication.")
    if table.reference_rows and table.reference_note:
        notes.append(f"Note on the paper's numbers: {escape(table.reference_note.rstrip('.'))}.")
    legend = ("Mean $\\pm$ sample std over n seeds, r" if (table.has_std or table.show_n) else "R") + (
        f"ounded to {table.decimals} decimals; best of our runs in bold, second underlined "
        "(ranked on the rounded values); - : not applicable or not available.")
    notes.append(legend)
    out.append(r"\par\smallskip")
    out.append("{\\footnotesize " + " \\\\\n".join(notes) + "}")
    out.append(r"\end{table}")
    return "\n".join(out) + "\n"
