"""A self-contained HTML page: provenance, warnings, every table, every figure (base64 PNG).

No external resource is referenced, so the single file can be mailed or opened offline.
"""
from __future__ import annotations

import base64
from html import escape
from typing import Optional

from typing import Mapping

from softennet.report.aggregate import Cell, Table
from softennet.report.claims import NUMERIC, HEADERS, claim_cells, claims_legend, skipped_cells, verdict_counts
from softennet.report.markdown import QUOTED_MARK, SAME_MARK, legend
from softennet.report.verdicts import VERDICTS

STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1200px;
color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #ddd}
table.results{border-collapse:collapse;margin:0.8em 0;font-size:0.92em}
table.results th,table.results td{padding:3px 9px;text-align:right;border-bottom:1px solid #eee}
table.results th{border-bottom:1px solid #999}
table.results td.name,table.results th.name{text-align:left}
table.results tr.ref td{color:#555;font-style:italic;background:#fafafa}
table.results tr.sep td{text-align:left;font-weight:600;background:#f0f0f0;font-style:normal}
table.results th.group{text-align:center;border-bottom:1px solid #999}
table.prov td{padding:2px 10px;vertical-align:top}table.prov td:first-child{font-weight:600;white-space:nowrap}
.notes{font-size:0.88em;color:#444}.warn{background:#fff4e0;border:1px solid #f0c060;padding:0.6em 1em}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:0.9em;color:#444}
u{text-decoration-thickness:2px}
table.results small{color:#555}table.claims td{text-align:left}
table.claims td.num{text-align:right;white-space:nowrap}
td.supported{color:#1a6b1a;font-weight:600}td.contradicted{color:#a01818;font-weight:600}
td.equivalent{color:#1a4f8b;font-weight:600}td.secondary{color:#777}
"""


def cell_html(cell: Cell) -> str:
    if cell.text is None:
        return "-"
    text = cell.text if cell.std_text is None else f"{cell.text}&nbsp;±&nbsp;{cell.std_text}"
    if cell.mark == "best":
        text = f"<strong>{text}</strong>"
    elif cell.mark == "second":
        text = f"<u>{text}</u>"
    if cell.same_as_best:
        text += f"<sup>{SAME_MARK}</sup>"
    if cell.ci_text is not None:
        text += f"<br><small>[{cell.ci_text[0]}, {cell.ci_text[1]}]</small>"
    return text


def table_html(table: Table) -> str:
    cols = table.columns
    lead = ["Model", "Data"] + (["n"] if table.show_n else [])
    out = [f'<h2 id="{escape(table.name)}">{escape(table.title)}</h2>']
    if table.caption:
        out.append(f"<p>{escape(table.caption)}</p>")
    out.append('<table class="results">')
    groups: list[list] = []
    for c in cols:
        if groups and groups[-1][0] == c.group:
            groups[-1][1] += 1
        else:
            groups.append([c.group, 1])
    if any(g for g, _ in groups):
        out.append("<tr>" + f'<th colspan="{len(lead)}"></th>'
                   + "".join(f'<th class="group" colspan="{n}">{escape(g)}</th>' if g else f'<th colspan="{n}"></th>'
                             for g, n in groups) + "</tr>")
    out.append("<tr>" + "".join(f'<th class="name">{h}</th>' if i < 2 else f"<th>{h}</th>"
                               for i, h in enumerate(lead))
               + "".join(f"<th>{escape(c.header())}</th>" for c in cols) + "</tr>")
    for row in table.rows:
        note = f"<sup>{row.note}</sup>" if row.note else ""
        cells = [f'<td class="name">{escape(row.display)}{note}</td>',
                 f'<td class="name">{escape(table.data_label or "ours")}</td>']
        if table.show_n:
            cells.append(f"<td>{row.n_text()}</td>")
        cells += [f"<td>{cell_html(row.cells[c.key])}</td>" for c in cols]
        out.append("<tr>" + "".join(cells) + "</tr>")
    if table.reference_rows:
        out.append(f'<tr class="ref sep"><td colspan="{len(lead) + len(cols)}">Quoted from the paper '
                   f"({escape(table.reference_data)} synthetic data), not ranked</td></tr>")
        for ref in table.reference_rows:
            mark = QUOTED_MARK if ref.quoted_other else ""
            cells = [f'<td class="name">{escape(ref.name)} (paper{mark})</td>',
                     f'<td class="name">{escape(table.reference_data)}, quoted</td>']
            if table.show_n:
                cells.append("<td></td>")
            cells += [f"<td>{cell_html(ref.cells[c.key])}</td>" for c in cols]
            out.append('<tr class="ref">' + "".join(cells) + "</tr>")
    out.append("</table>")
    notes = [f"<sup>{i}</sup> {escape(n)}" for i, n in enumerate(table.notes, 1)]
    notes.append(escape(" ".join(legend(table))))
    out.append('<p class="notes">' + "<br>".join(notes) + "</p>")
    return "\n".join(out)


def claims_html(section: Mapping) -> str:
    """The claims' verdicts (report.json's claims section) as a heading, a table and its legend."""
    records, skipped = section.get("claims") or [], section.get("claims_not_evaluated") or []
    out = ['<h2 id="claims">Claims</h2>']
    if not records and not skipped:
        return "\n".join(out + ["<p>No claims are declared in the sweeps of this report.</p>"])
    if records:
        out.append(f"<p>{len(records)} comparisons: {escape(verdict_counts(records))}.</p>")
    out.append('<table class="results claims">')
    out.append("<tr>" + "".join(f"<th>{escape(h)}</th>" for h in HEADERS) + "</tr>")
    previous = None
    for cells in [claim_cells(r) for r in records] + [skipped_cells(r) for r in skipped]:
        shown = [("" if i < 2 and (cells[0], cells[1]) == previous else c) for i, c in enumerate(cells)]
        previous = (cells[0], cells[1])
        tds = []
        for header, text in zip(HEADERS, shown):
            word = text.split(" at ")[0]  # "equivalent at 6 seeds": decided at that look
            css = "num" if header in NUMERIC else (word.replace(" ", "-") if word in VERDICTS and header == "Verdict"
                                                   else "secondary" if text == "secondary" else "")
            tds.append(f'<td class="{css}">{escape(text)}</td>' if css else f"<td>{escape(text)}</td>")
        out.append("<tr>" + "".join(tds) + "</tr>")
    out.append("</table>")
    out.append(f'<p class="notes">{escape(" ".join(claims_legend(section)))}</p>')
    return "\n".join(out)


def figure_html(caption: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<figure><img alt="{escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def render_page(title: str, tables: list[Table], provenance_lines: list[tuple[str, str]],
                figures: Optional[list[tuple[str, bytes]]] = None, warnings: Optional[list[str]] = None,
                claims: Optional[Mapping] = None) -> str:
    """The whole page. ``figures``: (caption, PNG bytes) in display order; ``claims``: report.json's
    claims section (a Claims table after the result tables), or ``None``."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>",
             f"<h1>{escape(title)}</h1>", '<table class="prov">']
    parts += [f"<tr><td>{escape(k)}</td><td>{escape(v)}</td></tr>" for k, v in provenance_lines]
    parts.append("</table>")
    if warnings:
        parts.append('<div class="warn"><strong>Missing or unfinished runs</strong><ul>'
                     + "".join(f"<li>{escape(w)}</li>" for w in warnings) + "</ul></div>")
    parts += [table_html(t) for t in tables]
    if claims is not None:
        parts.append(claims_html(claims))
    if figures:
        parts.append("<h2>Figures</h2>")
        parts += [figure_html(c, png) for c, png in figures]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
