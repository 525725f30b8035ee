"""A tick progress bar (rich) showing the current max distance error; silent when disabled."""

from __future__ import annotations

import sys
from types import TracebackType

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


class TickProgress:
    """Context manager: ``update(tick, max_distance_error)``. Writes to stderr only."""

    def __init__(self, total: int, enabled: bool = True, label: str = "ticks") -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("max |e| {task.fields[err]}"), TimeRemainingColumn(),
            transient=True, disable=not self.enabled,
        )
        self._task = self._progress.add_task(label, total=total, err="-")

    def __enter__(self) -> TickProgress:
        self._progress.start()
        return self

    def update(self, tick: int, max_error: float) -> None:
        self._progress.update(self._task, completed=tick, err=f"{max_error:.2e} m")

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._progress.stop()
