"""The bookkeeping of the games that finish while the learner trains."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["EpisodeStats"]

GameSink = Callable[..., None]
"""Called as ``sink(global_step, score, length)`` for each finished game, and as
``sink(global_step, score, length, success)`` where the env reports each game's success
(``info["episode"]["s"]``: MiniGrid's episodes)."""


def _mean_or_nan(values: Sequence[float] | deque[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


class EpisodeStats:
    """The raw scores and lengths of the games that end (and their success, where the env
    reports it): this iteration's, and the last ``window`` scores over iterations; each game
    is also handed to the ``sinks`` (the run logger's ``episodes.csv``, an ``on_episode``
    callback)."""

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
        self.successes: list[bool] = []
        """This iteration's successes, of the games whose env reports them."""

    def new_iteration(self) -> None:
        self.scores, self.lengths, self.successes = [], [], []

    def record(self, info: dict[str, Any], global_step: int) -> None:
        """Records the games that ended in the step of ``info`` (Gymnasium's episode
        statistics), which brought the run to ``global_step``."""
        if "_episode" not in info:
            return
        success = info["episode"].get("s")
        for i in np.flatnonzero(info["_episode"]):
            score = float(info["episode"]["r"][i])
            length = int(info["episode"]["l"][i])
            game: tuple[int, float, int] | tuple[int, float, int, bool] = (
                global_step, score, length)
            if success is not None:
                game = (*game, bool(success[i]))
                self.successes.append(bool(success[i]))
            self.scores.append(score)
            self.lengths.append(length)
            self.recent.append(score)
            for sink in self.sinks:
                sink(*game)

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
