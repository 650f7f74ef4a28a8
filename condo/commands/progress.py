"""Rich progress bars for long work, shared by every subcommand."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True)


@contextmanager
def progress_bar(description: str, total: int | None = None, enabled: bool = True) -> Iterator:
    """Yields ``update(done, total, info=None)`` for the stage callbacks (``progress=`` arguments)."""
    if not enabled:
        yield lambda done, total=None, info=None: None
        return
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}")]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, info="")

        def update(done: int, total: int | None = None, info: dict | None = None) -> None:
            text = ""
            if isinstance(info, dict) and "loss" in info:
                text = f"loss {info['loss']:.3f}"
            progress.update(task, completed=done, total=total, info=text)

        yield update
