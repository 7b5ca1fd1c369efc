"""Confidence intervals and "indistinguishable from best" marks on an aggregated table, from the
runs' per-frame metrics (the statistics of :mod:`softennet.report.table_stats`). No torch.

The rule that joins them to the bold / underline ranks of :mod:`softennet.report.aggregate`
(docs/verdicts.md, "The tables"):

- bold and underline are decided on the shown (rounded) means, so equal shown values share a mark;
- the column's reference row is the one with the best *unrounded* mean of the same cells (the first
  in table order on a tie). Rounding keeps the order, so the reference is always a bold row;
- a row is marked indistinguishable (:data:`softennet.report.markdown.SAME_MARK`) when the 95% t
  interval of its per-seed paired difference with the reference contains 0 (or there is none: one
  shared seed); a bold row tied with the reference on the shown value but not marked differs from
  it by more than the seeds' noise.

A column is marked only when every row with a shown value in it has per-frame metrics for all its
finished seeds; otherwise the reference might be a row the statistics cannot see, and no mark is
given in that column. Each row with per-frame metrics gets its CI (two seeds or more) either way.
"""
from __future__ import annotations

from typing import Mapping, Optional

from softennet.report.aggregate import Cell, Table, format_value
from softennet.report.frame_metrics import MetricStat, default_metric_stats
from softennet.report.table_stats import has_metric, rank_column, row_spread
from softennet.report.verdicts import Runs


def _shown(cell: Cell) -> bool:
    return cell.text is not None and cell.text not in ("nan", "inf", "-inf")


def _rows_with_frames(table: Table, runs: Mapping[str, Runs], stat: MetricStat) -> dict[str, Runs]:
    """The rows with a shown value of ``stat`` whose every finished seed has it in its frames."""
    out = {}
    for row in table.rows:
        tables = runs.get(row.label)
        if tables and _shown(row.cells[stat.name]) and all(has_metric(t, stat) for t in tables.values()):
            out[row.label] = tables
    return out


def annotate_column(table: Table, runs: Mapping[str, Runs], stat: MetricStat) -> None:
    """Set the CIs of column ``stat.name`` and, where every ranked row has frames, its marks."""
    cells = {row.label: row.cells[stat.name] for row in table.rows}
    with_frames = _rows_with_frames(table, runs, stat)
    for label, tables in with_frames.items():
        spread = row_spread(label, tables, stat)
        if spread.ci is not None:
            cells[label].ci = spread.ci
            cells[label].ci_text = tuple(format_value(v, table.decimals) for v in spread.ci)
    ranked = [label for label, cell in cells.items() if _shown(cell)]
    if stat.direction is None or len(ranked) < 2 or set(ranked) != set(with_frames):
        return
    ranking = rank_column(with_frames, stat, means={label: cells[label].mean for label in with_frames})
    for label in ranking.indistinguishable:
        cells[label].same_as_best = True
    table.rankings[stat.name] = {"best": ranking.best, "indistinguishable": list(ranking.indistinguishable),
                                 "untested": list(ranking.untested)}


def annotate_table(table: Table, runs: Mapping[str, Runs], stats: Optional[Mapping[str, MetricStat]] = None) -> None:
    """CIs and marks for every column of ``table`` that has a direction (``runs``: label -> seed ->
    FrameTable, the rows with per-frame metrics, from
    :func:`softennet.report.run_frames.collect_table_frames`). Changes the cells in place."""
    stats = default_metric_stats() if stats is None else stats
    for col in table.columns:
        if col.key in stats:
            annotate_column(table, runs, stats[col.key])
