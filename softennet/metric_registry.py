"""Every metric the harness computes, ranks or reports, in one table (no torch, no numpy).

A :class:`Metric` says what one key of ``metrics.json`` / ``metrics.jsonl`` is: its ``group``
(``depth``, ``lumen``, ``photometric``), its ``direction`` (``"min"``: lower is better, ``"max"``:
higher is better, ``None``: a diagnostic that nothing ranks on unless told a mode), its table
headers, the format of one value in a listing, and how evaluation gets the split's value from the
per-frame values of :data:`FRAME_COLUMNS` (``reduce`` over the columns ``of``).

Evaluation (:mod:`softennet.evaluation.metrics`), config validation (``eval.best_metric``), sweep specs
(``select``, ``report.columns``), the report's columns and ranking, winner selection and export all
read names and directions from here. Where a user names a metric without a mode, the mode is the
metric's direction (:func:`resolve_mode`); an unknown name is a :class:`MetricError` listing the
known ones.

Report tables round every column to the table's ``decimals`` (3, as in the paper); ``fmt`` is the
format of one value in a terminal listing (``softennet eval``, ``softennet train``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Optional

from softennet.errors import UserError

GROUPS = ("depth", "lumen", "photometric")
DIRECTIONS = ("min", "max")
# grouped header of each group in the LaTeX and HTML tables (the paper calls the lumen group Semantic)
GROUP_HEADERS = {"depth": "Depth", "lumen": "Semantic", "photometric": "Photometric"}
# how a split value is made from the frames' values (see Metric and softennet.evaluation.metrics.FrameValues)
REDUCTIONS = ("mean", "median", "std_over_median", "pooled_iou", "pooled_mean_iou")
# the columns that name a frame in the per-frame table (metrics_frames.csv): its sequence and the
# frame index of its file name
FRAME_KEYS = ("sequence", "index")
# the per-frame lumen pixel counts, in this order: class 1 (lumen) is the positive class
LUMEN_COUNTS = ("lumen_tp", "lumen_fp", "lumen_fn", "lumen_tn")


class MetricError(UserError, ValueError):
    """An unknown metric name, or a metric without a direction named where one is needed."""


@dataclass(frozen=True)
class FrameColumn:
    """One per-frame value of evaluation: a column of the per-frame table (one row per test frame)."""

    name: str
    group: str
    description: str


@dataclass(frozen=True)
class Metric:
    """One split-level metric. ``of``: the :data:`FRAME_COLUMNS` it is computed from; ``reduce``:
    one of :data:`REDUCTIONS`: ``mean``/``median`` of ``of[0]`` over the frames that have a value,
    ``std_over_median`` the (population) standard deviation of ``x / median(x)`` over them (the
    spread of the median-scaling ratios as Monodepth2 reports it); from the :data:`LUMEN_COUNTS`
    summed over the split, ``pooled_iou`` the lumen class's IoU and ``pooled_mean_iou`` the mean of
    both classes' IoUs (over the classes that occur)."""

    name: str
    group: str
    direction: Optional[str]
    text: str  # plain / Markdown / HTML header, without the arrow
    latex: str  # LaTeX header, without the arrow
    description: str
    reduce: str = "mean"
    of: tuple[str, ...] = ()
    fmt: str = ".4f"

    @property
    def task(self) -> str:
        """The model task the metric needs: ``"lumen"`` for the lumen group, else ``"depth"``."""
        return "lumen" if self.group == "lumen" else "depth"

    def format(self, value) -> str:
        """One value as a listing shows it (``fmt`` for finite floats, ``str`` otherwise)."""
        if isinstance(value, float) and math.isfinite(value):
            return f"{value:{self.fmt}}"
        return str(value)


_EIGEN = "after per-image median scaling, over the valid ground-truth pixels, averaged over frames"

FRAME_COLUMNS: dict[str, FrameColumn] = {
    c.name: c
    for c in (
        FrameColumn("abs_rel", "depth", "mean |gt - pred| / gt"),
        FrameColumn("sq_rel", "depth", "mean (gt - pred)^2 / gt (cm)"),
        FrameColumn("rmse", "depth", "root mean squared error (cm)"),
        FrameColumn("rmse_log", "depth", "root mean squared log error"),
        FrameColumn("a1", "depth", "fraction of pixels with max(gt/pred, pred/gt) < 1.25"),
        FrameColumn("a2", "depth", "fraction of pixels with max(gt/pred, pred/gt) < 1.25^2"),
        FrameColumn("a3", "depth", "fraction of pixels with max(gt/pred, pred/gt) < 1.25^3"),
        FrameColumn("scale", "depth", "median-scaling ratio median(gt) / median(pred)"),
        FrameColumn("photometric", "photometric",
                    "photometric error of the source warped with the predicted depth and pose, over the ego mask"),
        FrameColumn("photometric_identity", "photometric", "photometric error of the unwarped source, over the ego mask"),
        FrameColumn(LUMEN_COUNTS[0], "lumen", "pixels labelled lumen and predicted lumen"),
        FrameColumn(LUMEN_COUNTS[1], "lumen", "pixels labelled background and predicted lumen"),
        FrameColumn(LUMEN_COUNTS[2], "lumen", "pixels labelled lumen and predicted background"),
        FrameColumn(LUMEN_COUNTS[3], "lumen", "pixels labelled background and predicted background"),
    )
}


def _eigen(name: str, direction: str, text: str, latex: str) -> Metric:
    return Metric(name, "depth", direction, text, latex, f"{FRAME_COLUMNS[name].description}, {_EIGEN}",
                  of=(name,))


# in the order listings show them (the paper's columns first)
METRICS: dict[str, Metric] = {
    m.name: m
    for m in (
        _eigen("abs_rel", "min", "Abs Rel", "Abs Rel"),
        _eigen("sq_rel", "min", "Sq Rel", "Sq Rel"),
        _eigen("rmse", "min", "RMSE", "RMSE"),
        _eigen("rmse_log", "min", "RMSE log", "RMSE log"),
        _eigen("a1", "max", "δ<1.25", r"$\delta<1.25$"),
        _eigen("a2", "max", "δ<1.25²", r"$\delta<1.25^2$"),
        _eigen("a3", "max", "δ<1.25³", r"$\delta<1.25^3$"),
        Metric("lumen_iou", "lumen", "max", "Lumen IoU", "Lumen IoU",
               "IoU of the lumen class over the split's labelled pixels", "pooled_iou", LUMEN_COUNTS),
        Metric("mean_iou", "lumen", "max", "Mean IoU", "Mean IoU",
               "mean of the lumen and background IoUs (classes that occur)", "pooled_mean_iou", LUMEN_COUNTS),
        Metric("photometric", "photometric", "min", "Photometric", "Photometric",
               FRAME_COLUMNS["photometric"].description + ", averaged over frames", of=("photometric",)),
        # the data's own motion, the same for every model: a yardstick for photometric, never a ranking
        Metric("photometric_identity", "photometric", None, "Photometric (identity)", "Photometric (identity)",
               FRAME_COLUMNS["photometric_identity"].description + ", averaged over frames",
               of=("photometric_identity",)),
        # diagnostics of median scaling: how far the predicted scale is from the data's, and how much
        # it varies between frames
        Metric("scale_median", "depth", None, "Scale median", "Scale median",
               "median over frames of the median-scaling ratio", "median", ("scale",)),
        # Monodepth2's "std": the spread relative to the median, so that it does not grow with the
        # data's scale
        Metric("scale_std", "depth", None, "Scale std", "Scale std",
               "standard deviation over frames of the median-scaling ratio divided by its median "
               "(std(ratio / median(ratio)))", "std_over_median", ("scale",)),
    )
}

# the paper's Table I columns: the report's default columns and the terminal summary of a run
PAPER_COLUMNS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "lumen_iou", "mean_iou")
# the short list plotted per epoch in the training-curve figure
CURVE_METRICS = ("abs_rel", "rmse", "a1", "lumen_iou", "mean_iou")
# the key metrics a listing of runs shows when no sweep names its columns (`softennet runs ls`)
KEY_METRICS = CURVE_METRICS
# what ranks checkpoints and sweep winners when nobody says (a model without depth: the lumen IoU)
DEFAULT_METRIC = "abs_rel"
DEFAULT_LUMEN_METRIC = "lumen_iou"
# what picks the model `softennet reproduce` exports: steering needs the lumen head
EXPORT_METRIC = "mean_iou"
# an exported graph's accuracy on the test split, run by onnxruntime (the model card, the int8
# acceptance): these registry metrics plus the lumen-centre error in pixels the robot steers by (lower
# is better; not an evaluation metric: softennet.deployment.graph_eval measures it)
CENTRE_ERROR = "centre_error_px"
GRAPH_ACCURACY = ("abs_rel", "rmse", "lumen_iou")
GRAPH_FIGURES = (*GRAPH_ACCURACY, CENTRE_ERROR)
# how much worse than the fp32 graph an int8 graph may be (abs_rel up, lumen IoU down) and still be verified
INT8_TOLERANCE = {"abs_rel": 0.005, "lumen_iou": 0.01}


def figure_direction(name: str) -> str:
    """``min`` or ``max`` for one of :data:`GRAPH_FIGURES` (the centre error: ``min``)."""
    if name == CENTRE_ERROR:
        return "min"
    if name not in GRAPH_ACCURACY:
        raise MetricError(f"unknown graph figure {name!r}: expected one of {', '.join(GRAPH_FIGURES)}")
    return resolve_mode(name)


def known_names(also: Iterable[str] = ()) -> str:
    return ", ".join((*METRICS, *also))


def get_metric(name: str, where: str = "", also: Iterable[str] = ()) -> Metric:
    """The :class:`Metric` called ``name``; otherwise a :class:`MetricError` that starts with
    ``where`` (a key path, when given) and lists the known names (and ``also``, other accepted words)."""
    metric = METRICS.get(name) if isinstance(name, str) else None
    if metric is None:
        prefix = f"{where}: " if where else ""
        raise MetricError(f"{prefix}unknown metric {name!r}: expected one of {known_names(also)}")
    return metric


def check_name(name: str) -> str:
    """``name`` when it is a registered metric (for pydantic validators), else :class:`MetricError`."""
    get_metric(name)
    return name


def resolve_mode(name: str, mode: Optional[str] = None, where: str = "", mode_key: str = "a mode") -> str:
    """The mode that ranks metric ``name``: ``mode`` when the user gave one, else its direction.

    Raises :class:`MetricError` for an unknown name, a mode other than min/max, or a diagnostic
    (no direction) named without a mode; ``where`` (the key that named the metric) and ``mode_key``
    (where a mode would go) name the user's keys in the message.
    """
    metric = get_metric(name, where)
    prefix = f"{where}: " if where else ""
    if mode is not None:
        if mode not in DIRECTIONS:
            raise MetricError(f"{prefix}mode {mode!r}: expected min or max")
        return mode
    if metric.direction is None:
        raise MetricError(f"{prefix}{name} has no direction ({metric.description}): "
                          f"give {mode_key}, min or max, to rank on it")
    return metric.direction


def default_metric(tasks: Iterable[str]) -> str:
    """The metric that ranks a model with these tasks when its configuration names none it has."""
    return DEFAULT_METRIC if "depth" in tasks else DEFAULT_LUMEN_METRIC


def group_metrics(group: str) -> list[Metric]:
    """The metrics of one of :data:`GROUPS`, in :data:`METRICS` order."""
    if group not in GROUPS:
        raise ValueError(f"group: expected one of {', '.join(GROUPS)}, got {group!r}")
    return [m for m in METRICS.values() if m.group == group]


def frame_columns(group: Optional[str] = None) -> tuple[str, ...]:
    """The per-frame column names (of one group, or all), in :data:`FRAME_COLUMNS` order."""
    return tuple(c.name for c in FRAME_COLUMNS.values() if group is None or c.group == group)


def _check_table() -> None:
    """The table's own consistency, checked at import (a typo here would mislabel every report)."""
    for m in METRICS.values():
        if m.group not in GROUPS or m.direction not in (*DIRECTIONS, None) or m.reduce not in REDUCTIONS:
            raise AssertionError(f"metric registry: {m.name}: bad group, direction or reduce")
        if not m.of or any(c not in FRAME_COLUMNS for c in m.of):
            raise AssertionError(f"metric registry: {m.name}: 'of' must name frame columns, got {m.of}")
        if m.reduce.startswith("pooled") != (m.of == LUMEN_COUNTS):
            raise AssertionError(f"metric registry: {m.name}: a pooled IoU is made of LUMEN_COUNTS, and only it")
    for names in (PAPER_COLUMNS, CURVE_METRICS, KEY_METRICS, (DEFAULT_METRIC, DEFAULT_LUMEN_METRIC, EXPORT_METRIC)):
        unknown = [n for n in names if n not in METRICS]
        if unknown:
            raise AssertionError(f"metric registry: unregistered names {unknown}")


_check_table()
