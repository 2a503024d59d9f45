"""The one progress bar of long commands: a fraction done and a short line of what is happening."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

ProgressFn = Callable[[float, str], None]


@contextlib.contextmanager
def progress_bar(console: Console | None, title: str) -> Iterator[ProgressFn | None]:
    """Yields `update(fraction_done, info)`, or None when there is no console (quiet, tests)."""
    if console is None:
        yield None
        return
    columns = (TextColumn(f"[bold]{title}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(title, total=1.0, info="")

        def update(done: float, info: str) -> None:
            bar.update(task, completed=done, info=info)

        yield update
