"""Wall-clock timing of a training iteration's phases, and its steps per second."""

from __future__ import annotations

import time

__all__ = ["PhaseTimer", "StepRate"]


class _Phase:
    """One phase's accumulated seconds; a context manager that adds the time of its block."""

    __slots__ = ("_start", "seconds")

    def __init__(self) -> None:
        self.seconds = 0.0
        self._start = 0.0

    def __enter__(self) -> _Phase:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds += time.perf_counter() - self._start


class PhaseTimer:
    """Seconds per named phase, summed over its ``with timer.phase(name):`` blocks.

    Phases may nest (``rollout`` holds ``policy`` and ``env``); a phase is not re-entered
    within its own block. :meth:`subtract` takes out time that a block measured but that
    belongs elsewhere (the wrapper's own work inside the env step).
    """

    def __init__(self) -> None:
        self._phases: dict[str, _Phase] = {}

    def phase(self, name: str) -> _Phase:
        """The context manager that times a block of phase ``name``."""
        phase = self._phases.get(name)
        if phase is None:
            phase = self._phases[name] = _Phase()
        return phase

    def subtract(self, name: str, seconds: float) -> None:
        self.phase(name).seconds -= seconds

    def seconds(self, name: str) -> float:
        """The seconds of phase ``name`` so far (0 for a phase never entered)."""
        phase = self._phases.get(name)
        return 0.0 if phase is None else phase.seconds


class StepRate:
    """Agent steps per second since it was made: CleanRL's ``charts/SPS``."""

    def __init__(self, start_step: int) -> None:
        self.start_step = start_step
        self.start_time = time.perf_counter()

    def per_second(self, step: int) -> float:
        return (step - self.start_step) / max(time.perf_counter() - self.start_time, 1e-9)
