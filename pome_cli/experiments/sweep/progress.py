"""The sweep's display on stderr: runs done / running / failed / left, the sweep's aggregate
SPS and an ETA (a live rich bar in a terminal, a line every 10 s otherwise), and one event
line per run that starts, is retried, finishes, stops or fails.

The aggregate SPS (:class:`SweepRate`) is the driver's own measure: the agent steps of all the
sweep's runs (each run's ``global_step`` in its last ``metrics.csv`` row, a finished run's
total) taken since the first poll at which a run had logged an iteration, over the seconds
since. The runs' start-ups after that count (they are part of what the sweep takes), the
gaps between two runs' rows do not make it 0, and it stays measured after the last run ends.
The ETA is the steps left at that rate. Until a run has logged an iteration, and again until
the steps move on from that poll, both are ``—``.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from typing import Any

from pome_cli.runs.formatting import duration, number


class SweepRate:
    """The sweep's aggregate steps per second, from the first poll whose step count differs
    from the one the invocation started with (``clock``: seconds, ``time.monotonic`` by
    default)."""

    def __init__(self, clock: Callable[[], float] | None = None) -> None:
        self._clock = clock if clock is not None else time.monotonic
        self._initial: int | None = None
        self._start: tuple[int, float] | None = None

    def update(self, steps_done: int) -> float | None:
        """The rate at this poll, ``steps_done`` the steps of all the sweep's runs; ``None``
        while it is not measured (no run has logged an iteration yet, or no step since)."""
        now = self._clock()
        if self._initial is None:
            self._initial = steps_done
        if self._start is None:
            if steps_done == self._initial:
                return None
            self._start = (steps_done, now)
        start_steps, start_time = self._start
        if steps_done <= start_steps or now <= start_time:
            return None
        return (steps_done - start_steps) / (now - start_time)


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

    def update(self, counts: dict[str, int], sps: float | None, eta: float | None, *,
               force: bool = False) -> None:
        """Shows the runs' counts, the aggregate ``sps`` and the ``eta`` in seconds (``—``
        for ``None``)."""
        left = counts["pending"] + counts["interrupted"]
        status = (f"running {counts['running']} | failed {counts['failed']} | left {left} | "
                  f"{number(sps, 0)} SPS | ETA {duration(eta)}")
        if self._progress is not None:
            self._progress.update(self._task, completed=counts["finished"], status=status)
            return
        now = time.monotonic()
        if force or now - self._last_line >= self.interval:
            self._last_line = now
            print(f"[sweep] done {counts['finished']} | {status}", file=sys.stderr, flush=True)
