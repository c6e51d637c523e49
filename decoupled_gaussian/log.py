"""Logging and progress bars through rich; ``--quiet`` turns the bars off.

Long stages wrap their loops in :func:`track`, so the CLI, the demo and the
tests share one switch instead of each stage checking a flag.
"""
from __future__ import annotations

import time
from typing import Iterable, Iterator, TypeVar

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")

console = Console(stderr=True)
_state = {"quiet": False}


def set_quiet(quiet: bool) -> None:
    """Silence progress bars and info messages (errors still print)."""
    _state["quiet"] = quiet


def is_quiet() -> bool:
    """Whether ``--quiet`` is on: libraries that print on their own (Warp's start-up banner) are told too."""
    return _state["quiet"]


def info(message: str, style: str = "") -> None:
    """A progress message, plain text in ``style`` (a rich style such as "bold"): a path in it such as
    ``scan[/x]`` is printed as written, never read as markup (rich raised MarkupError after a stage's work)."""
    if not _state["quiet"]:
        console.print(escape(message), style=style or None, soft_wrap=True)


def warn(message: str) -> None:
    """A warning; the message is plain text (a path such as ``out[/x]`` is not rich markup)."""
    console.print(f"[yellow]warning:[/yellow] {escape(message)}")


def error(message: str) -> None:
    """The one line a user mistake ends with; plain text, as :func:`warn`."""
    console.print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar (elapsed, remaining), unless quiet."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)
    with Bar(total, description) as bar:
        for item in items:
            yield item
            bar.update()


class Bar:
    """A progress bar whose text can change as it runs (loss, PSNR, counts); silent when quiet.

    Use as a context manager: ``with Bar(total, "prepare") as bar: bar.update(info="loss 0.1")``.
    """

    def __init__(self, total: int, description: str, completed: int = 0):
        self.total, self.description, self.completed = total, description, completed
        self._progress = None

    def __enter__(self) -> "Bar":
        self._plain = not _state["quiet"] and not console.is_terminal
        self._last_print = 0.0
        if not _state["quiet"] and not self._plain:
            columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            self._progress = Progress(*columns, console=console)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.description, total=self.total, completed=self.completed, info="")
        return self

    def update(self, advance: int = 1, info: str | None = None) -> None:
        self.completed += advance
        if self._plain and (time.time() - self._last_print > 30 or self.completed == self.total):
            # logs (CI, nohup) get a line every 30 s instead of a live bar
            self._last_print = time.time()
            total = self.total if self.total else "?"
            console.print(escape(f"{self.description}: {self.completed}/{total} {info or ''}"))
        if self._progress is not None:
            kwargs = {} if info is None else {"info": info}
            self._progress.update(self._task, advance=advance, **kwargs)

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
