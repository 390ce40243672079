"""The progress bar a run shows, in a terminal (`pgsim run / resume`) and in a notebook (`pgsim.run`): cells done of
all, failed, in flight, elapsed and ETA. It is the driver's `on_progress` callback."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from pgsim.orchestrator.driver import ProgressCallback


@contextlib.contextmanager
def progress_bar(description: str, total: int, console: Console | None = None) -> Iterator[ProgressCallback]:
    """A progress bar for the duration of a run; yields the callback the driver reports its counts to."""
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("failed {task.fields[failed]}  in flight {task.fields[running]}"),
                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task(description, total=total, failed=0, running=0)

        def on_progress(counts: dict[str, int]) -> None:
            bar.update(task, completed=counts["done"] + counts["failed"], failed=counts["failed"],
                       running=counts["running"])

        yield on_progress


@contextlib.contextmanager
def maybe_progress(description: str, total: int, show: bool,
                   console: Console | None = None) -> Iterator[ProgressCallback | None]:
    """progress_bar when `show`, else no callback."""
    if not show:
        yield None
        return
    with progress_bar(description, total, console) as on_progress:
        yield on_progress
