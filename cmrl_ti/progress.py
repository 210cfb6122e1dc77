"""The one progress bar of long work (training stages, fits): rich, on stderr, off when not wanted."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress


def progress_bar(enabled: bool = True, *, console: Console | None = None, info: bool = True) -> Progress:
    """A rich progress bar: description, bar, done/total, elapsed, ETA and (``info``) a free ``info`` field that
    every task then needs (``add_task(..., info="")``). ``console``: where to draw (default: rich's).
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn()]
    if info:
        columns.append(TextColumn("{task.fields[info]}"))
    return Progress(*columns, console=console, disable=not enabled)
