"""``pome run``'s progress rate: measured from the end of the first iteration, with a fake
clock, so that start-up and compilation (in the first iteration) never reach the SPS or the
ETA shown."""

from __future__ import annotations

import io
import re
from dataclasses import fields

from rich.console import Console

from pome_cli.runs import formatting
from pome_cli.runs.metrics import IterationMetrics
from pome_cli.runs.progress import WARMING_UP, TrainingProgress


class FakeClock:
    """Seconds that move only when told to."""

    def __init__(self, start: float = 1_000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now


def a_record(step: int, *, sps: float, seconds: float) -> IterationMetrics:
    """A record at ``step`` whose ``charts/SPS`` is ``sps`` and whose rollout and update took
    ``seconds``."""
    values: dict[str, float] = {f.name: 0.5 for f in fields(IterationMetrics)}
    values.update(global_step=step, iteration=1, sps=sps, recent_score=21.5, alpha=0.1,
                  rollout_s=seconds / 2, update_s=seconds / 2)
    return IterationMetrics(**values)  # type: ignore[arg-type]


def test_the_rate_starts_at_the_end_of_the_first_iteration() -> None:
    clock = FakeClock()
    progress = TrainingProgress(10_000_000, 0, title="Breakout", console=Console(
        file=io.StringIO()), clock=clock)
    assert progress.rate(1_024) is None  # the first iteration: start-up and compilation
    clock.now += 4.0
    assert progress.rate(5_120) == 1_024.0  # 4,096 steps in the 4 s since
    clock.now += 6.0
    assert progress.rate(11_264) == 1_024.0  # 10,240 steps in 10 s
    same = TrainingProgress(100, 0, title="x", console=Console(file=io.StringIO()),
                            clock=FakeClock())
    same.rate(10)
    assert same.rate(20) is None  # no time has passed: nothing measured


def test_the_first_iteration_says_warming_up_not_its_start_up_rate() -> None:
    """The first iteration took 1,024 s with compilation in it (1 SPS by ``charts/SPS``,
    an ETA of 116 days): the display says it is warming up; then the rate since."""
    clock = FakeClock()
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=200, color_system=None)
    progress = TrainingProgress(10_000_000, 0, title="Breakout", console=console, clock=clock)
    with progress:
        progress.update(a_record(1_024, sps=1.0, seconds=1_024.0))
        clock.now += 12.0
        progress.update(a_record(13_312, sps=12.0, seconds=2.0))  # 12,288 steps in 12 s
    first, second = out.getvalue().strip().splitlines()
    assert f"| {WARMING_UP} |" in first and "ETA —" in first and "1 SPS" not in first
    assert "| 1,024 SPS |" in second
    assert re.findall(r"ETA (\S+)", second) == [formatting.clock((10_000_000 - 13_312) / 1_024)]


def test_the_bar_says_warming_up_too() -> None:
    clock = FakeClock()
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=200, color_system=None)
    progress = TrainingProgress(10_000_000, 0, title="Breakout", console=console, clock=clock)
    with progress:
        progress.update(a_record(1_024, sps=1.0, seconds=1_024.0))
        progress._progress.refresh()  # type: ignore[union-attr]
        frame = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())
        assert WARMING_UP in frame and "1 SPS" not in frame
        clock.now += 12.0
        progress.update(a_record(13_312, sps=12.0, seconds=2.0))
    last = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue()).split("\r")[-1]
    assert "1,024 SPS" in last and WARMING_UP not in last


def test_a_run_of_one_iteration_shows_its_own_rate_and_no_time_left() -> None:
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=200, color_system=None)
    progress = TrainingProgress(2_048, 0, title="CartPole-v1", console=console,
                                clock=FakeClock())
    progress.update(a_record(2_048, sps=512.0, seconds=4.0))
    assert out.getvalue().strip() == ("[CartPole-v1] step 2,048/2,048 | 512 SPS | score 21.5 | "
                                      "α 0.100 | ETA 00:00:00")
