"""The terminal progress display of ``pome run``: a rich bar, or plain lines when piped.

Both write steps, SPS, the score, α and the ETA through :mod:`pome_cli.runs.formatting`, so
they read the same: ``1,024/10,000`` steps, ETA ``00:11:42`` (``2d 03:00:00`` over a day).
The SPS shown is the steps since the end of the first iteration shown over the time since,
and the ETA the steps left at that rate: start-up and the first iteration (which holds the
env's start, ``torch.compile``'s compilation and the first fit's warm-up) are left out, where
``charts/SPS`` counts them. Until a second iteration has ended the rate is not measured: the SPS
says :data:`WARMING_UP` and the ETA ``—`` (a run whose first iteration is its last shows
``charts/SPS`` and an ETA of zero).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, ProgressColumn, Task, TextColumn
from rich.text import Text

from pome_cli.runs import formatting
from pome_cli.runs.metrics import IterationMetrics

WARMING_UP = "warming up"
"""What the SPS says until the rate is measured (at the first iteration shown)."""
LINE_EVERY = 10.0
"""Seconds between the plain lines (the last iteration's line is always written)."""


class _ElapsedColumn(ProgressColumn):
    """The time since the bar started, as a :func:`~pome_cli.runs.formatting.clock`."""

    def render(self, task: Task) -> Text:
        return Text(formatting.clock(task.elapsed or 0.0), style="progress.elapsed")


class TrainingProgress:
    """Steps done/total, SPS, recent mean score, α and ETA, updated once per iteration.

    ``console``: where the bar or the lines go (default: stderr); a bar when it is a terminal.
    ``clock``: the seconds the rate is measured with (default: ``time.monotonic``).
    """

    def __init__(
        self, total_steps: int, start_step: int, *, title: str, console: Console | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.total = total_steps
        self.console = console if console is not None else Console(stderr=True)
        self.interactive = self.console.is_terminal
        self._clock = clock if clock is not None else time.monotonic
        self._last_line = -float("inf")
        self.title = title
        self._progress: Progress | None = None
        self._first: tuple[int, float] | None = None
        """The step and the time of the first update: where the rate starts."""
        if self.interactive:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TextColumn("{task.fields[steps]} steps"),
                TextColumn("{task.fields[sps]}"),
                TextColumn("score {task.fields[score]}"),
                TextColumn("α {task.fields[alpha]}"),
                _ElapsedColumn(),
                TextColumn("ETA {task.fields[eta]}"),
                console=self.console,
                transient=False,
            )
            self._task = self._progress.add_task(
                title, total=total_steps, completed=start_step,
                steps=formatting.progress(start_step, total_steps),
                sps=f"{formatting.MISSING} SPS", score=formatting.MISSING,
                alpha=formatting.MISSING, eta=formatting.MISSING,
            )

    def __enter__(self) -> TrainingProgress:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.stop()

    def rate(self, step: int) -> float | None:
        """Steps per second from the first update (the end of the first iteration shown) to
        this one at ``step``; ``None`` at the first update, while nothing is measured."""
        now = self._clock()
        if self._first is None:
            self._first = (step, now)
            return None
        first_step, first_time = self._first
        elapsed = now - first_time
        return (step - first_step) / elapsed if elapsed > 0 else None

    def update(self, metrics: IterationMetrics) -> None:
        """Shows one iteration's record (the ``on_iteration`` callback of ``PPOTrainer.train``)."""
        step = metrics.global_step
        steps = formatting.progress(step, self.total)
        score, alpha = formatting.number(metrics.recent_score), formatting.number(metrics.alpha, 3)
        rate = self.rate(step)
        if rate is not None:
            sps, eta = f"{formatting.number(rate, 0)} SPS", formatting.eta(self.total - step, rate)
        elif step >= self.total:  # the only iteration shown is the last
            sps, eta = f"{formatting.number(metrics.sps, 0)} SPS", formatting.clock(0.0)
        else:
            sps, eta = WARMING_UP, formatting.MISSING
        if self._progress is not None:
            self._progress.update(
                self._task, completed=step, steps=steps, sps=sps, score=score, alpha=alpha,
                eta=eta,
            )
            return
        now = self._clock()
        if now - self._last_line >= LINE_EVERY or step >= self.total:
            self._last_line = now
            print(
                f"[{self.title}] step {steps} | {sps} | score {score} | α {alpha} | "
                f"ETA {eta}",
                file=self.console.file,
                flush=True,
            )
