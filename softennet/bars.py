"""Progress bars: rich's ``Progress``, always on stderr, so that what a command prints on stdout (a
summary, JSON, a path) can be captured or piped without the bar in it.

:func:`event_bars` draws the progress events of result code (:mod:`softennet.events`) as bars: the
texts below are presentation only, outside the code digest, so editing them stales no run.
"""
from __future__ import annotations

import contextlib
from typing import Iterator, Optional

from softennet.events import ProgressEvent, ProgressFn

# a bar's description per stage of softennet.events.STAGES ({label}: the event's label)
STAGE_TEXT = {
    "train": "[bold]train[/] ep {epoch}",
    "eval": "[bold]eval[/] {label}",
    "pseudo_labels": "[bold]pseudo-labels[/]",
    "decode": "decoding {label}",
    "verify": "checking {label}",
}


def progress_bar(*columns, **kwargs):
    """``rich.progress.Progress(*columns, **kwargs)`` drawing on stderr."""
    from rich.console import Console
    from rich.progress import Progress

    return Progress(*columns, console=Console(stderr=True), **kwargs)


def _train_info(event: ProgressEvent) -> str:
    losses = event.info.get("losses") or {}
    parts = [f"{k}={losses[k]:.3f}" for k in ("total", "depth", "lumen") if k in losses]
    if event.info.get("pairs_per_s") is not None:
        parts.append(f"{event.info['pairs_per_s']:.1f} pairs/s")
    return " ".join(parts)


class EventBars:
    """A :data:`~softennet.events.ProgressFn` drawing one bar per stage and label on stderr (a
    stage counting towards an unknown total shows a count); use it inside ``with bars.display:``."""

    def __init__(self, transient: bool = False):
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

        self.display = progress_bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                    TimeRemainingColumn(), TextColumn("{task.fields[info]}"), transient=transient)
        self.tasks: dict[tuple[str, str], int] = {}

    def __call__(self, event: ProgressEvent) -> None:
        key = (event.stage, event.label)
        description = STAGE_TEXT[event.stage].format(label=event.label, **event.info)
        info = _train_info(event) if event.stage == "train" else ""
        if key not in self.tasks:
            self.tasks[key] = self.display.add_task(description, total=event.total, info=info)
        self.display.update(self.tasks[key], completed=event.done, total=event.total, description=description,
                            info=info)


@contextlib.contextmanager
def event_bars(enabled: bool = True, transient: bool = False) -> Iterator[Optional[ProgressFn]]:
    """``with event_bars(enabled) as progress:`` a progress callback for result code that draws bars
    on stderr while the block runs (:class:`EventBars`), or None when not ``enabled``."""
    if not enabled:
        yield None
        return
    bars = EventBars(transient=transient)
    with bars.display:
        yield bars


__all__ = ["STAGE_TEXT", "EventBars", "event_bars", "progress_bar"]
