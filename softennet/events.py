"""Progress events: how result code reports its progress without drawing it (no torch, no rich here).

The modules the code digest covers (:data:`softennet.fingerprint.CODE_DEPENDENCIES`) print nothing
and draw no bars. Their long loops take an optional ``progress`` callback (:data:`ProgressFn`) and
call it through :func:`emit` with a :class:`ProgressEvent` after each unit of work. What the events
become is the caller's business: the commands draw them as bars on stderr
(:func:`softennet.bars.event_bars`), the sweep worker writes the training steps to ``progress.json``.
So a bar's text or look changes in ``softennet.bars`` or ``softennet.commands``, never in a module
whose edit would make every finished run stale.

This module is outside the digest too: it only carries events, which cannot change a result.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional

# what each stage counts, and what its events' label and info hold
STAGES = {
    "train": "optimiser steps of a run, over all its epochs (info: epoch, losses, pairs_per_s)",
    "eval": "frames evaluated (label: the split)",
    "pseudo_labels": "frames given pseudo-labels by the depth run",
    "decode": "video frames decoded into the frame cache (label: the video's file name; total None: unknown)",
    "verify": "frames read by a full check of a data folder (label: the sequence)",
}


@dataclass(frozen=True)
class ProgressEvent:
    """``done`` of ``total`` units of ``stage`` (:data:`STAGES`) are finished."""

    stage: str
    done: int
    total: Optional[int]  # None: not known in advance
    label: str = ""       # what is being worked through, where a stage has several (a split, a video)
    info: Mapping[str, Any] = field(default_factory=dict)  # per stage, see STAGES


ProgressFn = Callable[[ProgressEvent], None]


def check_progress(progress: Any) -> Optional[ProgressFn]:
    """``progress`` as a callback or None (None and False: no progress). Anything else, ``True``
    included (result code draws no bars of its own), is a TypeError naming what to pass."""
    if progress is None or progress is False:
        return None
    if not callable(progress):
        raise TypeError(f"progress: expected a callable taking a softennet.events.ProgressEvent, or None; got "
                        f"{progress!r} (for bars on stderr pass the callback of softennet.bars.event_bars())")
    return progress


def emit(progress: Optional[ProgressFn], stage: str, done: int, total: Optional[int], label: str = "",
         **info: Any) -> None:
    """Call ``progress`` (None or False: nothing) with ``ProgressEvent(stage, done, total, label, info)``."""
    if stage not in STAGES:
        raise ValueError(f"progress event: unknown stage {stage!r} (expected one of {', '.join(STAGES)})")
    callback = check_progress(progress)
    if callback is not None:
        callback(ProgressEvent(stage, done, total, label, info))


__all__ = ["STAGES", "ProgressEvent", "ProgressFn", "check_progress", "emit"]
