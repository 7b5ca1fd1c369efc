"""How per-frame values become a split value: the one rule that evaluation, the report and the
ONNX graph check call (no torch).

:func:`split_value` reduces a metric's per-frame columns (:attr:`Metric.of`) the way its
:attr:`Metric.reduce` in :mod:`softennet.metric_registry` says:

- ``mean`` / ``median``: of ``of[0]`` over the frames that have a value;
- ``std_over_median``: the population standard deviation of ``x / median(x)`` over them (the spread
  of the median-scaling ratios as Monodepth2 reports it);
- ``pooled_iou`` / ``pooled_mean_iou``: from the :data:`~softennet.metric_registry.LUMEN_COUNTS`
  summed over the frames, the lumen class's IoU / the mean of both classes' IoUs over the classes
  that occur (a class in neither prediction nor ground truth has no IoU).

A frame "has no value" where its entry is None or NaN.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from softennet.metric_registry import REDUCTIONS, Metric


def frame_array(values: Sequence) -> np.ndarray:
    """(F,) float64 of per-frame values, NaN where a frame has none (None or NaN)."""
    return np.array([math.nan if v is None else v for v in values], dtype=np.float64)


def class_ious(tp: float, fp: float, fn: float, tn: float) -> np.ndarray:
    """(2,) IoU of the background (0) and lumen (1) classes from summed pixel counts, NaN for a class
    in neither prediction nor ground truth: IoU_c = TP_c / (TP_c + FP_c + FN_c)."""
    hits = np.array([tn, tp], dtype=np.float64)
    union = np.array([tn + fp + fn, tp + fp + fn], dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, hits / np.maximum(union, 1), np.nan)


def _mean_of_defined(values: np.ndarray) -> float:
    present = values[~np.isnan(values)]
    return float(present.mean()) if present.size else math.nan


def _std_over_median(x: np.ndarray) -> float:
    return float(np.std(x / np.median(x)))


# reduce -> f(values of of[0] with a value (n,) float64) -> float
_OF_FRAMES: dict[str, Callable[[np.ndarray], float]] = {
    "mean": lambda x: float(np.mean(x)),
    "median": lambda x: float(np.median(x)),
    "std_over_median": _std_over_median,
}
# reduce -> f(class IoUs (2,)) -> float
_POOLED: dict[str, Callable[[np.ndarray], float]] = {
    "pooled_iou": lambda ious: float(ious[1]),
    "pooled_mean_iou": _mean_of_defined,
}
if set(_OF_FRAMES) | set(_POOLED) != set(REDUCTIONS):
    raise AssertionError(f"reductions: the rules {sorted({*_OF_FRAMES, *_POOLED})} must be the registry's {REDUCTIONS}")


def is_pooled(metric: Metric) -> bool:
    """Whether ``metric`` is reduced from summed pixel counts (not from one value per frame)."""
    return metric.reduce in _POOLED


def split_value(metric: Metric, columns: Mapping[str, Sequence]) -> Optional[float]:
    """The split value of ``metric`` from per-frame ``columns`` (name -> one value per frame, None or
    NaN where a frame has none); None when a column it needs is absent or no frame has a value."""
    if any(name not in columns for name in metric.of):
        return None
    values = [frame_array(columns[name]) for name in metric.of]
    has = ~np.isnan(values[0])
    if not has.any():
        return None
    if is_pooled(metric):  # metric.of is LUMEN_COUNTS (tp, fp, fn, tn)
        totals = [float(np.nansum(v)) for v in values]
        return _POOLED[metric.reduce](class_ious(*totals))
    return _OF_FRAMES[metric.reduce](values[0][has])
