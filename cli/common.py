"""What every command shares: one-line errors and rich progress bars."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from karnet_data.errors import KarnetError

P = ParamSpec("P")
R = TypeVar("R")

console = Console(stderr=True)


def fails_cleanly(func: Callable[P, R]) -> Callable[P, R]:
    """A KarnetError becomes one line on stderr and exit code 1; anything else is a real bug."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except KarnetError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from None

    return wrapper


@contextmanager
def progress_bar(description: str, total: int | None) -> Iterator[Callable[[int, str], None]]:
    """A rich progress bar; yields `advance(n, message)`. Quiet when stderr is not a terminal."""
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[message]}"),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(description, total=total, message="")

        def advance(n: int, message: str = "") -> None:
            progress.update(task, advance=n, message=message)

        yield advance
