"""The bookkeeping of the games that finish while the learner trains."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["EpisodeStats"]

GameSink = Callable[[int, float, int], None]
"""Called as ``sink(global_step, score, length)`` for each finished game."""


def _mean_or_nan(values: Sequence[float] | deque[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


class EpisodeStats:
    """The raw scores and lengths of the games that end: this iteration's, and the last
    ``window`` scores over iterations; each game is also handed to the ``sinks`` (the run
    logger's ``episodes.csv``, an ``on_episode`` callback)."""

    def __init__(
        self,
        sinks: Sequence[GameSink] = (),
        *,
        window: int = 100,
        recent: Sequence[float] = (),
    ) -> None:
        self.sinks = tuple(sinks)
        self.recent: deque[float] = deque(recent, maxlen=window)
        """The last ``window`` scores, starting from ``recent`` (a resumed run's games)."""
        self.scores: list[float] = []
        self.lengths: list[int] = []

    def new_iteration(self) -> None:
        self.scores, self.lengths = [], []

    def record(self, info: dict[str, Any], global_step: int) -> None:
        """Records the games that ended in the step of ``info`` (Gymnasium's episode
        statistics), which brought the run to ``global_step``."""
        if "_episode" not in info:
            return
        for i in np.flatnonzero(info["_episode"]):
            score = float(info["episode"]["r"][i])
            length = int(info["episode"]["l"][i])
            self.scores.append(score)
            self.lengths.append(length)
            self.recent.append(score)
            for sink in self.sinks:
                sink(global_step, score, length)

    @property
    def mean_score(self) -> float:
        """This iteration's mean score (NaN: no game ended)."""
        return _mean_or_nan(self.scores)

    @property
    def mean_length(self) -> float:
        """This iteration's mean length in agent steps (NaN: no game ended)."""
        return _mean_or_nan(self.lengths)

    @property
    def recent_mean_score(self) -> float:
        """The mean of the last ``window`` scores (NaN: no game ended yet)."""
        return _mean_or_nan(self.recent)
