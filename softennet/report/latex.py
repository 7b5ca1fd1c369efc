r"""LaTeX rendering (booktabs) of an aggregated :class:`~softennet.report.aggregate.Table`.

Grouped headers like the paper's Table I (``Depth`` over the depth metrics, ``Semantic`` over the
IoUs), ``\textbf`` for the best, ``\underline`` for the second best, a superscript dagger after a
value the seeds cannot tell from the column's best, ``\textsuperscript`` footnotes. The 95% CIs
of a row go on a line of their own under it, in ``\scriptsize``. Needs ``\usepackage{booktabs}``.
"""
from __future__ import annotations

from typing import Mapping

from softennet.report.aggregate import Cell, Table
from softennet.report.claims import HEADERS, NUMERIC, claim_cells, claims_legend, skipped_cells
from softennet.report.columns import COLUMNS
from softennet.report.markdown import same_mark_sentence

SAME_MARK = r"\textsuperscript{\dag}"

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
    # without T1 font encoding (LaTeX's default OT1) these three print as other glyphs (¡ ¿ —)
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    "|": r"\textbar{}",
    "±": r"$\pm$",
    "→": r"$\rightarrow$",
    "−": "-",
    "α": r"$\alpha$",
    "δ": r"$\delta$",
    "↓": r"$\downarrow$",
    "↑": r"$\uparrow$",
    "×": r"$\times$",
    "≤": r"$\leq$",
    "≥": r"$\geq$",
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
        text = f"\\textbf{{{text}}}"
    elif cell.mark == "second":
        text = f"\\underline{{{text}}}"
    return text + (SAME_MARK if cell.same_as_best else "")


def ci_line(cells: list[Cell], lead: int) -> str:
    """The line under a row with its cells' CIs (empty cells where there is none), or ``""``."""
    if not any(c.ci_text is not None for c in cells):
        return ""
    texts = [f"{{\\scriptsize [{c.ci_text[0]}, {c.ci_text[1]}]}}" if c.ci_text is not None else "" for c in cells]
    return " & ".join([""] * lead + texts) + r" \\"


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
        below = ci_line([row.cells[c.key] for c in cols], lead)
        if below:
            out.append(below)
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
    if table.has_ci:
        legend += (" The line under a row: the 95\\% confidence intervals of its means over several seeds "
                   "(Student t over the seeds).")
    if table.rankings:
        legend += f" {SAME_MARK}~{escape(same_mark_sentence())}"
    notes.append(legend)
    out.append(r"\par\smallskip")
    out.append("{\\footnotesize " + " \\\\\n".join(notes) + "}")
    out.append(r"\end{table}")
    return "\n".join(out) + "\n"


def _claims_by_table(section: Mapping) -> dict[str, list[tuple[str, list[str]]]]:
    """(metric, cells) of every comparison (evaluated, then not evaluated), grouped by sweep in
    first-seen order."""
    grouped: dict[str, list[tuple[str, list[str]]]] = {}
    for record, cells in ([(r, claim_cells(r)) for r in section.get("claims") or []]
                          + [(r, skipped_cells(r)) for r in section.get("claims_not_evaluated") or []]):
        grouped.setdefault(record["table"], []).append((record["metric"], cells))
    return grouped


def _claim_line(metric: str, cells: list[str], keep: list[int], first: bool) -> str:
    metric_col = HEADERS.index("Metric")
    shown = []
    for i in keep:
        if i == metric_col and metric in COLUMNS:
            shown.append(COLUMNS[metric].latex_header())
        else:
            shown.append("" if i == 0 and not first else escape(cells[i]))
    return " & ".join(shown) + r" \\"


def render_claims(section: Mapping, label_prefix: str = "tab:claims-") -> str:
    """One ``table`` environment per sweep with the verdicts of its claims (``""`` without claims)."""
    keep = [i for i, h in enumerate(HEADERS) if h != "Table"]
    out = []
    for sweep, rows in _claims_by_table(section).items():
        out += [r"\begin{table}[t]", r"\centering", r"\footnotesize",
                f"\\caption{{Claims of {escape(sweep)}: seed-level paired t verdicts}}",
                f"\\label{{{label_prefix}{sweep}}}",
                "\\begin{tabular}{" + "".join("r" if HEADERS[i] in NUMERIC else "l" for i in keep) + "}", r"\toprule",
                " & ".join(escape(HEADERS[i]) for i in keep) + r" \\", r"\midrule"]
        previous = None
        for metric, cells in rows:
            out.append(_claim_line(metric, cells, keep, cells[0] != previous))
            previous = cells[0]
        out += [r"\bottomrule", r"\end{tabular}", r"\par\smallskip",
                "{\\footnotesize " + escape(" ".join(claims_legend(section))).replace("<", "$<$") + "}",
                r"\end{table}", ""]
    return "\n".join(out)
