"""The ``sweep run`` display: overall counts and ETA, and one progress bar per run in training.

Per-run progress comes from each run's ``progress.json`` (written by the worker, in whatever
process or host it runs), so the display works the same for every executor. On a terminal it is a
rich live view; otherwise (logs, CI) it prints one line per event and a periodic summary line.
"""
from __future__ import annotations

import time
from typing import Optional

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table


def _fmt_s(seconds: Optional[float]) -> str:
    if seconds is None:
        return "?"
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def estimate_eta(snap: dict, now: Optional[float] = None) -> Optional[float]:
    """Seconds left: each running run's remaining time from its step rate, plus the pending runs at
    the mean duration seen so far (or the running runs' projected duration), over the worker slots."""
    now = time.time() if now is None else now
    store = snap["store"]
    projected, remaining = [], 0.0
    for rid in snap["running"]:
        prog = store.progress(rid) or {}
        step, total, since = prog.get("step"), prog.get("total_steps"), snap["started"].get(rid)
        if step and total and since:
            elapsed = now - since
            proj = elapsed * total / step
            projected.append(proj)
            remaining += max(0.0, proj - elapsed)
    typical = (sum(snap["durations"]) / len(snap["durations"]) if snap["durations"]
               else (sum(projected) / len(projected) if projected else None))
    if typical is None:
        return None if snap["pending"] or snap["running"] else 0.0
    return (remaining + snap["pending"] * typical) / max(1, snap["slots"])


class SweepDisplay:
    """Live view of a sweep run (see the module docstring)."""

    def __init__(self, console: Optional[Console] = None, refresh_s: float = 1.0, quiet: bool = False):
        if console is None:
            console = Console(stderr=True)
            if not console.is_terminal:  # logs and CI: one line per event, never wrapped at 80 columns
                console = Console(stderr=True, width=400)
        self.console = console
        self.live_mode = self.console.is_terminal and not quiet
        self.quiet = quiet
        self.refresh_s = refresh_s
        self._live: Optional[Live] = None
        self._bars = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=self.console)
        self._tasks: dict[str, int] = {}
        self._last_line = 0.0

    def _header(self, snap: dict) -> str:
        eta = estimate_eta(snap)
        return (f"sweep: {snap['done']}/{snap['total']} done, {len(snap['running'])} running"
                + (f", {len(snap['elsewhere'])} in another process" if snap["elsewhere"] else "")
                + f", {len(snap['failed'])} failed, {snap['pending']} pending, ETA {_fmt_s(eta)}")

    def _render(self, snap: dict):
        table = Table.grid()
        table.add_row(self._header(snap))
        return Group(table, self._bars)

    def _sync_bars(self, snap: dict) -> None:
        store = snap["store"]
        for rid in list(self._tasks):
            if rid not in snap["running"]:
                self._bars.remove_task(self._tasks.pop(rid))
        for rid in snap["running"]:
            prog = store.progress(rid) or {}
            if rid not in self._tasks:
                self._tasks[rid] = self._bars.add_task(f"{snap['names'].get(rid, rid)} ({rid})",
                                                       total=prog.get("total_steps") or None, info="")
            info = f"ep {prog['epoch']}" if prog.get("epoch") is not None else "starting"
            if prog.get("pairs_per_s"):
                info += f" {prog['pairs_per_s']:.1f} pairs/s"
            self._bars.update(self._tasks[rid], completed=prog.get("step") or 0,
                              total=prog.get("total_steps") or None, info=info)

    def start(self, snap: dict) -> None:
        if self.live_mode:
            self._live = Live(self._render(snap), console=self.console, refresh_per_second=2, transient=False)
            self._live.start()
        elif not self.quiet:
            self.console.print(self._header(snap), highlight=False)

    def event(self, msg: str) -> None:
        if self.quiet:
            return
        if self._live is not None:
            self._live.console.print(msg, highlight=False, markup=False)
        else:
            self.console.print(msg, highlight=False, markup=False)

    def update(self, snap: dict) -> None:
        if self._live is not None:
            self._sync_bars(snap)
            self._live.update(self._render(snap))
        elif not self.quiet and time.time() - self._last_line > 30:
            self._last_line = time.time()
            self.console.print(self._header(snap), highlight=False)

    def stop(self, snap: dict) -> None:
        if self._live is not None:
            self._sync_bars({**snap, "running": []})
            self._live.update(self._render({**snap, "running": []}))
            self._live.stop()
            self._live = None
        elif not self.quiet:
            self.console.print(self._header({**snap, "running": []}), highlight=False)

