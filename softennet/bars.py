"""Progress bars: rich's ``Progress``, always on stderr, so that what a command prints on stdout (a
summary, JSON, a path) can be captured or piped without the bar in it."""
from __future__ import annotations


def progress_bar(*columns, **kwargs):
    """``rich.progress.Progress(*columns, **kwargs)`` drawing on stderr."""
    from rich.console import Console
    from rich.progress import Progress

    return Progress(*columns, console=Console(stderr=True), **kwargs)
