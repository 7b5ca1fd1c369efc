"""Pick a sweep's winner from the finished runs in the store."""
from __future__ import annotations

import math
from typing import Optional

from softennet.metric_registry import DIRECTIONS, MetricError, resolve_mode
from softennet.sweep.spec import SweepError, SweepSpec, Variant, unique_variants
from softennet.sweep.store import RunStore


def selection_rule(specs: list[SweepSpec], metric: Optional[str] = None,
                   mode: Optional[str] = None) -> tuple[str, str]:
    """The ``(metric, mode)`` that picks the winner of ``specs``.

    No ``metric``: the first spec's ``select`` (its mode, unless ``mode`` overrides it). A ``metric``
    without a ``mode``: the metric's direction from :mod:`softennet.metric_registry`. Raises
    :class:`SweepError` for an unknown metric or mode, or a metric without a direction and no mode.
    """
    if not specs:
        raise SweepError("select_winner: no sweep given")
    if mode is not None and mode not in DIRECTIONS:
        raise SweepError(f"select: mode: {mode!r}: expected min or max")
    if metric is None:
        return specs[0].select.metric, mode or specs[0].select.mode
    try:
        return metric, resolve_mode(metric, mode, where="select: metric")
    except MetricError as exc:
        raise SweepError(str(exc)) from None


def select_winner(specs: list[SweepSpec], store: RunStore, metric: Optional[str] = None,
                  mode: Optional[str] = None) -> tuple[Variant, dict]:
    """The finished run with the best ``metric`` (the rule of :func:`selection_rule`).

    Runs without that metric (a lumen-only baseline ranked on a depth metric) or with a non-finite
    value are not candidates. Ties go to the run listed first. Raises :class:`SweepError` when no run
    qualifies, saying how many are done.
    """
    metric, mode = selection_rule(specs, metric, mode)
    best: Optional[tuple[Variant, dict]] = None
    candidates = unique_variants(specs)
    done = 0
    for v in candidates:
        metrics = store.metrics(v.id)
        if metrics is None:
            continue
        done += 1
        value = metrics.get(metric)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            continue
        if best is None or (value < best[1][metric] if mode == "min" else value > best[1][metric]):
            best = (v, metrics)
    if best is None:
        names = ", ".join(s.name for s in specs)
        raise SweepError(f"{names}: no finished run has metric {metric} ({done} of {len(candidates)} runs done "
                         f"in {store.root}): run `softennet sweep run` first")
    return best
