"""Scores made comparable across tasks: each task's scores mapped linearly so that 0 and 1
mean the same on every task, for the aggregates (IQM, mean, performance profile) of
:mod:`~pome_cli.experiments.report.intervals`.

One rule per task, the first that applies:

* ``human``: an Atari game of the paper's tables, human-normalised,
  ``(s − random) / (human − random)``, with the random and human scores of
  ``pome_cli/reference_scores/atari_random_human.csv`` (DeepMind's dqn_zoo ``atari_data.py``);
* ``random-best``: a task with a measured random policy's score
  (``pome_cli/reference_scores/random_scores.csv``, written by ``bench/random_scores.py``):
  ``(s − random) / (best − random)``, ``best`` the best final score of any finished run of
  the report on the task (when it beats the random score);
* ``worst-best``: otherwise, ``(s − worst) / (best − worst)`` over the final scores of the
  report's finished runs on the task.

A task whose rule leaves no spread (``1`` at or below ``0``: a single score, or all equal) has
no normalised score, and is left out of the aggregates.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

ATARI_FILE = "reference_scores/atari_random_human.csv"
"""The random and human scores of the paper's 49 Atari games (package data of pome_cli)."""
RANDOM_FILE = "reference_scores/random_scores.csv"
"""A uniform random policy's score on MinAtar and MuJoCo tasks (package data of pome_cli)."""

RULES = {
    "human": "human-normalised: (s − random)/(human − random), the random and human scores of "
             f"`pome_cli/{ATARI_FILE}` (DeepMind's dqn_zoo `atari_data.py`)",
    "random-best": "(s − random)/(best − random): the random policy's score measured by "
                   f"`bench/random_scores.py` (`pome_cli/{RANDOM_FILE}`) and the best final "
                   "score of a finished run of this report on the task",
    "worst-best": "(s − worst)/(best − worst) over the final scores of this report's finished "
                  "runs on the task (no reference score for it)",
}
"""What each rule computes, as the report says it."""


@dataclass(frozen=True)
class RandomScore:
    """A random policy's mean raw return on a task, and how it was measured."""

    score: float
    episodes: int
    seed: int


@dataclass(frozen=True)
class Normalization:
    """A task's linear map of raw scores: ``zero`` ↦ 0 and ``one`` ↦ 1."""

    task: str
    rule: str
    """A key of :data:`RULES`."""
    zero: float
    one: float
    reference: str = ""
    """The id the reference score was looked up by (empty for ``worst-best``)."""
    note: str = ""

    @property
    def defined(self) -> bool:
        """Whether the map exists: finite ends, ``one`` above ``zero``."""
        return math.isfinite(self.zero) and math.isfinite(self.one) and self.one > self.zero

    def __call__(self, scores: Sequence[float] | np.ndarray | float) -> np.ndarray:
        """``(scores − zero) / (one − zero)`` (NaN when the map is not :attr:`defined`)."""
        values = np.asarray(scores, float)
        if not self.defined:
            return np.full_like(values, np.nan)
        return (values - self.zero) / (self.one - self.zero)


def _read(name: str) -> list[dict[str, str]]:
    text = resources.files("pome_cli").joinpath(name).read_text()
    return list(csv.DictReader(io.StringIO(text)))


@cache
def atari_random_human() -> dict[str, tuple[float, float]]:
    """``{game: (random, human)}`` of the paper's Atari games, as shipped."""
    return {row["game"]: (float(row["random"]), float(row["human"]))
            for row in _read(ATARI_FILE)}


@cache
def random_scores() -> dict[str, RandomScore]:
    """``{env id: RandomScore}`` of the tasks ``bench/random_scores.py`` measured, as shipped."""
    return {row["env"]: RandomScore(float(row["random_score"]), int(row["episodes"]),
                                    int(row["seed"]))
            for row in _read(RANDOM_FILE)}


def lookup_id(name: str) -> str:
    """The id a task's reference scores are stored under: the canonical id
    (:func:`~pome_cli.runs.env_ids.canonical_env_id`), with a MinAtar game's directory name
    (``MinAtar-Breakout``) read as its id (``MinAtar/Breakout-v1``)."""
    from pome_cli.runs.env_ids import canonical_env_id, minatar_id

    name = canonical_env_id(name)
    if name.startswith("MinAtar-"):
        return minatar_id("MinAtar/" + name.removeprefix("MinAtar-")) or name
    return name


def reference_id(task: str, env_ids: Iterable[str | None] = ()) -> str:
    """The lookup id of a task: its runs' config ``env.id`` when they agree on one (it keeps
    the version a directory name drops), else the task's name."""
    ids = {lookup_id(i) for i in env_ids if i}
    return ids.pop() if len(ids) == 1 else lookup_id(task)


def normalization(task: str, finals: Sequence[float],
                  env_ids: Iterable[str | None] = ()) -> Normalization:
    """The task's :class:`Normalization` by the first rule that applies (see the module),
    ``finals`` the final scores of the report's finished runs on it."""
    ref = reference_id(task, env_ids)
    seen = [f for f in finals if math.isfinite(f)]
    best = max(seen, default=float("nan"))
    worst = min(seen, default=float("nan"))
    atari = atari_random_human()
    if ref in atari:
        random, human = atari[ref]
        return Normalization(task, "human", random, human, ref)
    measured = random_scores().get(ref)
    note = ""
    if measured is not None:
        if best > measured.score:
            return Normalization(task, "random-best", measured.score, best, ref,
                                 f"random: mean of {measured.episodes} episodes, seed "
                                 f"{measured.seed}")
        note = f"no run beats the random score {measured.score:.4g}"
    if not best > worst:
        note = "; ".join(filter(None, [note, "no spread of final scores: not normalised"]))
    return Normalization(task, "worst-best", worst, best, "", note)


def task_normalizations(finals: dict[str, list[float]],
                        env_ids: dict[str, list[str | None]]) -> dict[str, Normalization]:
    """:func:`normalization` of each task of ``finals`` (``{task: final scores}``)."""
    return {task: normalization(task, scores, env_ids.get(task, ()))
            for task, scores in finals.items()}
