"""The report's view of a metric column: headers with direction arrows, the grouped header, the
direction ranks use. Every fact about a metric comes from :mod:`softennet.metric_registry`;
metrics with no direction (the median-scaling and photometric diagnostics) are shown but never ranked.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from softennet.errors import UserError
from softennet.metric_registry import GROUP_HEADERS, METRICS, PAPER_COLUMNS, Metric, get_metric


@dataclass(frozen=True)
class Column:
    """One metric column. ``direction`` is ``"min"``, ``"max"`` or ``None`` (not ranked)."""

    key: str
    text: str  # plain / Markdown / HTML header, without the arrow
    latex: str  # LaTeX header, without the arrow
    group: str  # grouped header in LaTeX and HTML: "Depth", "Semantic", "Photometric"
    direction: Optional[str]

    @classmethod
    def of(cls, metric: Metric) -> "Column":
        return cls(metric.name, metric.text, metric.latex, GROUP_HEADERS[metric.group], metric.direction)

    @property
    def arrow(self) -> str:
        return {"min": "↓", "max": "↑"}.get(self.direction or "", "")

    @property
    def latex_arrow(self) -> str:
        return {"min": r"$\downarrow$", "max": r"$\uparrow$"}.get(self.direction or "", "")

    def header(self) -> str:
        """Plain header with the direction arrow, e.g. ``"Abs Rel ↓"``."""
        return f"{self.text} {self.arrow}".rstrip()

    def latex_header(self) -> str:
        return f"{self.latex} {self.latex_arrow}".rstrip()


COLUMNS: dict[str, Column] = {name: Column.of(metric) for name, metric in METRICS.items()}

DEFAULT_COLUMNS = PAPER_COLUMNS


def get_columns(keys, where: str = "columns") -> list[Column]:
    """Resolve metric names into :class:`Column` records; an unknown name is a :class:`UserError`."""
    keys = list(keys)
    if not keys:
        raise UserError(f"{where}: no metric columns given (known: {', '.join(COLUMNS)})")
    out = [COLUMNS[get_metric(key, where).name] for key in keys]  # MetricError: a UserError
    if len(set(keys)) != len(keys):
        raise UserError(f"{where}: metric listed twice in {keys}")
    return out
