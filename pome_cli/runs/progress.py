"""The terminal progress display of ``pome run``: a rich bar, or plain lines when piped."""

from __future__ import annotations

import sys
import time
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from pome_cli.runs import formatting
from pome_cli.runs.metrics import IterationMetrics


class TrainingProgress:
    """Steps done/total, SPS, recent mean score, α and ETA, updated once per iteration."""

    def __init__(self, total_steps: int, start_step: int, *, title: str) -> None:
        self.total = total_steps
        self.console = Console(stderr=True)
        self.interactive = self.console.is_terminal
        self._last_line = 0.0
        self.title = title
        self._progress: Progress | None = None
        if self.interactive:
            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("steps"),
                TextColumn("{task.fields[sps]} SPS"),
                TextColumn("score {task.fields[score]}"),
                TextColumn("α {task.fields[alpha]}"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=self.console,
                transient=False,
            )
            self._task = self._progress.add_task(
                title, total=total_steps, completed=start_step, sps="—", score="—", alpha="—"
            )

    def __enter__(self) -> TrainingProgress:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.stop()

    def update(self, metrics: IterationMetrics) -> None:
        """Shows one iteration's record (the ``on_iteration`` callback of ``Trainer.train``)."""
        step, sps = metrics.global_step, metrics.sps
        score, alpha = formatting.number(metrics.recent_score), formatting.number(metrics.alpha, 3)
        if self._progress is not None:
            self._progress.update(
                self._task, completed=step, sps=f"{sps:,.0f}", score=score, alpha=alpha
            )
            return
        now = time.monotonic()
        if now - self._last_line >= 10.0 or step >= self.total:
            self._last_line = now
            eta = (self.total - step) / sps if sps and sps > 0 else float("nan")
            print(
                f"[{self.title}] step {step:,}/{self.total:,} | {sps:,.0f} SPS | "
                f"score {score} | α {alpha} | ETA {formatting.clock(eta)}",
                file=sys.stderr,
                flush=True,
            )
