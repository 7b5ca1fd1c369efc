"""Pick a sweep's winner from the finished runs in the store."""
from __future__ import annotations

import math
from typing import Optional

from softennet.sweep.spec import METRIC_NAMES, SweepError, SweepSpec, Variant, unique_variants
from softennet.sweep.store import RunStore


def select_winner(specs: list[SweepSpec], store: RunStore, metric: Optional[str] = None,
                  mode: Optional[str] = None) -> tuple[Variant, dict]:
    """The finished run with the best ``metric`` (default: the first spec's ``select``).

    Runs without that metric (a lumen-only baseline ranked on abs_rel) or with a non-finite value
    are not candidates. Ties go to the run listed first. Raises :class:`SweepError` when no run
    qualifies, saying how many are done.
    """
    if not specs:
        raise SweepError("select_winner: no sweep given")
    metric = metric or specs[0].select.metric
    mode = mode or specs[0].select.mode
    if metric not in METRIC_NAMES:
        raise SweepError(f"select: metric: unknown metric {metric!r}: expected one of {', '.join(METRIC_NAMES)}")
    if mode not in ("min", "max"):
        raise SweepError(f"select: mode: {mode!r}: expected min or max")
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
