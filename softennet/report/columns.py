"""What each metric column is: its header text per format, its group and its direction.

Directions follow the paper: lower is better for the error metrics, higher for the accuracies and
IoUs. Columns with no direction (the median-scaling diagnostics) are shown but never ranked.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from softennet.errors import UserError


@dataclass(frozen=True)
class Column:
    """One metric column. ``direction`` is ``"min"``, ``"max"`` or ``None`` (not ranked)."""

    key: str
    text: str  # plain / Markdown / HTML header, without the arrow
    latex: str  # LaTeX header, without the arrow
    group: str  # "Depth", "Semantic" or "" (grouped header in LaTeX and HTML)
    direction: Optional[str]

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


COLUMNS: dict[str, Column] = {
    c.key: c
    for c in (
        Column("abs_rel", "Abs Rel", "Abs Rel", "Depth", "min"),
        Column("sq_rel", "Sq Rel", "Sq Rel", "Depth", "min"),
        Column("rmse", "RMSE", "RMSE", "Depth", "min"),
        Column("rmse_log", "RMSE log", "RMSE log", "Depth", "min"),
        Column("a1", "δ<1.25", r"$\delta<1.25$", "Depth", "max"),
        Column("a2", "δ<1.25²", r"$\delta<1.25^2$", "Depth", "max"),
        Column("a3", "δ<1.25³", r"$\delta<1.25^3$", "Depth", "max"),
        Column("lumen_iou", "Lumen IoU", "Lumen IoU", "Semantic", "max"),
        Column("mean_iou", "Mean IoU", "Mean IoU", "Semantic", "max"),
        Column("scale_median", "Scale median", "Scale median", "", None),
        Column("scale_std", "Scale std", "Scale std", "", None),
    )
}

DEFAULT_COLUMNS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "lumen_iou", "mean_iou")


def get_columns(keys, where: str = "columns") -> list[Column]:
    """Resolve metric names into :class:`Column` records; an unknown name is a :class:`UserError`."""
    keys = list(keys)
    if not keys:
        raise UserError(f"{where}: no metric columns given (known: {', '.join(COLUMNS)})")
    out = []
    for key in keys:
        if key not in COLUMNS:
            raise UserError(f"{where}: unknown metric {key!r}; expected one of {', '.join(COLUMNS)}")
        out.append(COLUMNS[key])
    if len(set(keys)) != len(keys):
        raise UserError(f"{where}: metric listed twice in {keys}")
    return out
