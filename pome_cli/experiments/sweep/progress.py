"""The sweep's display on stderr: runs done / running / failed / left, the aggregate SPS of
the runs in flight and an ETA (a live rich bar in a terminal, a line every 10 s otherwise),
and one event line per run that starts, is retried, finishes, stops or fails.
"""

from __future__ import annotations

import contextlib
import sys
import time
from typing import Any

from pome_cli.runs.formatting import duration


class SweepProgress:
    """Runs done / running / failed / left, aggregate SPS and ETA: a rich bar, or lines."""

    def __init__(self, total_runs: int, *, interval: float = 10.0) -> None:
        from rich.console import Console

        self.console = Console(stderr=True)
        self.interactive = self.console.is_terminal
        self.interval = interval
        self._last_line = 0.0
        self._progress: Any = None
        self._live = contextlib.ExitStack()
        if self.interactive:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            self._progress = Progress(
                TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
                TextColumn("runs done | {task.fields[status]}"), console=self.console,
            )
            self._task = self._progress.add_task("sweep", total=total_runs, status="")

    def __enter__(self) -> SweepProgress:
        """Starts the live bar, if there is one (rich's ``Progress`` is a context manager)."""
        self._live.enter_context(self._progress or contextlib.nullcontext())
        return self

    def __exit__(self, *exc: Any) -> None:
        self._live.close()

    def event(self, message: str) -> None:
        """One line about one run (finished, failed, ...)."""
        if self._progress is not None:
            self._progress.console.print(message, markup=False, highlight=False)
        else:
            print(message, file=sys.stderr, flush=True)

    def update(self, counts: dict[str, int], sps: float, eta: float, *,
               force: bool = False) -> None:
        left = counts["pending"] + counts["interrupted"]
        status = (f"running {counts['running']} | failed {counts['failed']} | left {left} | "
                  f"{sps:,.0f} SPS | ETA {duration(eta)}")
        if self._progress is not None:
            self._progress.update(self._task, completed=counts["finished"], status=status)
            return
        now = time.monotonic()
        if force or now - self._last_line >= self.interval:
            self._last_line = now
            print(f"[sweep] done {counts['finished']} | {status}", file=sys.stderr, flush=True)
