"""How commands print: tables and lines to stdout, progress to stderr, JSON on request.

Every command that prints data takes ``--json``: one JSON document (or, for ``watch``, one JSON
object per line) on stdout, in the protocol's JSON form (PROTOCOL.md), nothing else on stdout.
Progress bars go to stderr, so ``wynda … --json | jq`` always works.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from schemas import codec
from schemas.messages import Message

__all__ = ["as_json", "console", "print_json", "print_table", "progress"]


def console() -> Console:
    """A console on the current stdout (looked up each time: tests capture sys.stdout)."""
    # Not a terminal (a pipe, a log, a test): wide enough that no table column is cut.
    width = None if sys.stdout.isatty() else 200
    return Console(file=sys.stdout, highlight=False, width=width)


def as_json(message: Message) -> Any:
    """A message as plain JSON data (the protocol's JSON form)."""
    return json.loads(codec.encode(message, "json"))


def print_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2, sort_keys=False) + "\n")


def print_table(title: str | None, columns: Sequence[str], rows: Sequence[Sequence[Any]],
                *, right: Sequence[str] = ()) -> None:
    """A plain table (no box drawing beyond a header rule, so it reads well in logs)."""
    table = Table(title=title, box=None, header_style="bold", title_justify="left",
                  pad_edge=False)
    for name in columns:
        table.add_column(name, justify="right" if name in right else "left", no_wrap=True)
    for row in rows:
        table.add_row(*(str(cell) for cell in row))
    console().print(table)


@contextmanager
def progress(description: str, total: float | None) -> Iterator[Any]:
    """A progress bar on stderr; yields ``update(completed)``."""
    bar = Progress(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(),
                   TimeElapsedColumn(), console=Console(file=sys.stderr),
                   transient=False)
    with bar:
        task = bar.add_task(description, total=total)

        def update(completed: float, text: str | None = None) -> None:
            bar.update(task, completed=completed,
                       description=description if text is None else text)

        yield update
