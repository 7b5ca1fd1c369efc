"""Confidence intervals and "indistinguishable from best" marks on an aggregated table, from the
rows' per-seed table values (the statistics of :mod:`softennet.report.table_stats`). No torch.

The rule that joins them to the bold / underline ranks of :mod:`softennet.report.aggregate`
(docs/verdicts.md, "The tables"):

- bold and underline are decided on the shown (rounded) means, so equal shown values share a mark;
- the column's reference row is the one with the best *unrounded* mean of the same cells (the first
  in table order on a tie). Rounding keeps the order, so the reference is always a bold row;
- a row is marked indistinguishable (:data:`softennet.report.markdown.SAME_MARK`) when the 95% t
  interval of its per-seed paired difference with the reference contains 0 (or there is none: one
  shared seed); a bold row tied with the reference on the shown value but not marked differs from
  it by more than the seeds' noise.

A column is marked only when every row with a shown value in it has per-seed values (for the run
store: per-frame metrics for all its finished seeds); otherwise the reference might be a row the
statistics cannot see, and no mark is given in that column. Each row with values gets its CI (two
seeds or more) either way. The values come from the runs' per-frame metrics
(:meth:`softennet.report.run_frames.TableFrames.values`) or from what a report recorded
(:mod:`softennet.report.rejudge`); annotating replaces whatever intervals and marks the table held.
"""
from __future__ import annotations

from typing import Mapping, Optional

from softennet.report.aggregate import Cell, Table, format_value
from softennet.report.frame_metrics import MetricStat, default_metric_stats
from softennet.report.table_stats import rank_rows, spread_of
from softennet.report.verdicts import RowValues, SeedValues


def _shown(cell: Cell) -> bool:
    return cell.text is not None and cell.text not in ("nan", "inf", "-inf")


def _rows_with_values(table: Table, rows: Mapping[str, RowValues], metric: str) -> dict[str, SeedValues]:
    """The rows with a shown value of ``metric`` that have per-seed values of it (every finished seed)."""
    return {row.label: rows[row.label].metrics[metric] for row in table.rows
            if row.label in rows and _shown(row.cells[metric]) and metric in rows[row.label].metrics}


def _clear_column(table: Table, metric: str) -> None:
    for row in table.rows:
        cell = row.cells[metric]
        cell.ci, cell.ci_text, cell.same_as_best = None, None, False
    table.rankings.pop(metric, None)


def annotate_column(table: Table, rows: Mapping[str, RowValues], stat: MetricStat) -> None:
    """Set the CIs of column ``stat.name`` and, where every ranked row has values, its marks."""
    _clear_column(table, stat.name)
    cells = {row.label: row.cells[stat.name] for row in table.rows}
    with_values = _rows_with_values(table, rows, stat.name)
    for label, values in with_values.items():
        spread = spread_of(label, stat.name, values)
        if spread.ci is not None:
            cells[label].ci = spread.ci
            cells[label].ci_text = tuple(format_value(v, table.decimals) for v in spread.ci)
    ranked = [label for label, cell in cells.items() if _shown(cell)]
    if stat.direction is None or len(ranked) < 2 or set(ranked) != set(with_values):
        return
    ranking = rank_rows(with_values, stat.name, stat.direction, means={label: cells[label].mean for label in with_values})
    for label in ranking.indistinguishable:
        cells[label].same_as_best = True
    table.rankings[stat.name] = {"best": ranking.best, "indistinguishable": list(ranking.indistinguishable),
                                 "untested": list(ranking.untested)}


def annotate_table(table: Table, rows: Mapping[str, RowValues], stats: Optional[Mapping[str, MetricStat]] = None) -> None:
    """CIs and marks for every column of ``table`` that has a direction (``rows``: label ->
    :class:`~softennet.report.verdicts.RowValues`, the rows with per-seed values, e.g.
    :attr:`softennet.report.verdicts.TableValues.rows`). Changes the cells in place."""
    stats = default_metric_stats() if stats is None else stats
    for col in table.columns:
        if col.key in stats:
            annotate_column(table, rows, stats[col.key])
        else:  # never compared: no interval or mark, whatever the table held
            _clear_column(table, col.key)
