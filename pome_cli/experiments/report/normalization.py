"""Scores made comparable across tasks: each task's scores mapped linearly so that 0 and 1
mean the same on every task, for the aggregates (IQM, mean, performance profile) of
:mod:`~pome_cli.experiments.report.intervals`.

One rule per task, the first that applies. The first three use fixed per-task constants,
shipped in ``pome_cli/reference_scores/`` (its README gives their sources), so a task's
normalised scores are the same in every report, whichever runs and variants it holds:

* ``human``: an Atari game of the paper's tables, human-normalised,
  ``(s − random) / (human − random)``, with the random and human scores of
  :data:`ATARI_FILE` (DeepMind's DQN Zoo ``atari_data.py``);
* ``random-expert``: a MuJoCo task of :data:`D4RL_FILE`, ``(s − random) / (expert − random)``
  with D4RL's reference scores (``REF_MIN_SCORE`` / ``REF_MAX_SCORE`` of ``d4rl/infos.py``);
* ``random-upper``: a MinAtar game of :data:`UPPER_FILE`,
  ``(s − random) / (upper − random)``, ``random`` a uniform random policy's score measured by
  ``bench/random_scores.py`` (:data:`RANDOM_FILE`) and ``upper`` the game's frozen upper
  reference.

A task without fixed references falls back to constants of the report's own runs, which
change with the runs in the report (the report says so):

* ``random-best``: a task with a measured random score only, ``(s − random) / (best −
  random)``, ``best`` the best final score of any finished run of the report on the task
  (when it beats the random score);
* ``worst-best``: otherwise, ``(s − worst) / (best − worst)`` over the final scores of the
  report's finished runs on the task.

A task whose rule leaves no spread (``1`` at or below ``0``) has no normalised score, and is
left out of the aggregates.

A learning curve (the IQM curve's rolling scores over agent steps) of a task without fixed
references uses the task's map widened to hold every point of the curves drawn on it
(:meth:`Normalization.widened`): the fallbacks' constants are final scores, which the early
steps fall far below, so the curve stays within [0, 1] by construction. A task with fixed
references keeps its map on the curve too (below 0: below the random score; above 1: past the
human, expert or upper score).

A reference file with a malformed row (a missing field, a value that is not a finite number,
a duplicate id, ``1`` not above ``0``) or without a row it needs (one of the paper's Atari
games; the random score under a MinAtar game's upper reference) is refused with a
:class:`~pome_cli.runs.errors.UserError` naming the file and the row.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

from pome_cli.runs.errors import UserError

REFERENCE_DIR = "reference_scores"
"""The package data directory of the reference files (in ``pome_cli``)."""
ATARI_FILE = "atari_random_human.csv"
"""The random and human scores of the paper's 49 Atari games."""
D4RL_FILE = "d4rl_random_expert.csv"
"""D4RL's random and expert reference scores of the MuJoCo tasks."""
UPPER_FILE = "minatar_upper.csv"
"""The frozen upper reference of each MinAtar game."""
RANDOM_FILE = "random_scores.csv"
"""A uniform random policy's score on MinAtar and MuJoCo tasks (``bench/random_scores.py``)."""

FIXED_RULES = ("human", "random-expert", "random-upper")
"""The rules whose constants are fixed per task (the same in every report)."""

RULES = {
    "human": "human-normalised: (s − random)/(human − random), the random and human scores of "
             f"`pome_cli/{REFERENCE_DIR}/{ATARI_FILE}` (DeepMind's DQN Zoo `atari_data.py`)",
    "random-expert": "(s − random)/(expert − random): D4RL's reference scores "
                     f"(`pome_cli/{REFERENCE_DIR}/{D4RL_FILE}`, `REF_MIN_SCORE` and "
                     "`REF_MAX_SCORE` of D4RL's `d4rl/infos.py`, defined on D4RL's v0–v2 "
                     "gym-MuJoCo tasks and applied here to the v4 envs)",
    "random-upper": "(s − random)/(upper − random): the random policy's score measured by "
                    f"`bench/random_scores.py` (`pome_cli/{REFERENCE_DIR}/{RANDOM_FILE}`) and "
                    f"the game's frozen upper reference (`pome_cli/{REFERENCE_DIR}/"
                    f"{UPPER_FILE}`: the best final score of the 150 runs of "
                    "`docs/results/minatar_study/`, fixed, never recomputed)",
    "random-best": "(s − random)/(best − random): the random policy's score measured by "
                   f"`bench/random_scores.py` (`pome_cli/{REFERENCE_DIR}/{RANDOM_FILE}`) and "
                   "the best final score of a finished run of this report on the task (no "
                   "upper reference: it changes with the runs in the report)",
    "worst-best": "(s − worst)/(best − worst) over the final scores of this report's finished "
                  "runs on the task (no reference score: both change with the runs in the "
                  "report)",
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
    """The id the reference scores were looked up by (empty for ``worst-best``)."""
    note: str = ""

    @property
    def fixed(self) -> bool:
        """Whether both ends are fixed per-task constants (a rule of :data:`FIXED_RULES`),
        not taken from the report's runs."""
        return self.rule in FIXED_RULES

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

    def widened(self, scores: Sequence[float] | np.ndarray) -> Normalization:
        """The map of a learning curve: for a task without fixed references, ``zero`` lowered
        to the lowest of ``scores`` and ``one`` raised to their highest (NaNs ignored), so
        that each of them maps into [0, 1]; a map of fixed references (:attr:`fixed`), one
        not :attr:`defined` or one that holds them already is returned unchanged."""
        values = np.asarray(scores, float)
        values = values[np.isfinite(values)]
        if self.fixed or not self.defined or not len(values):
            return self
        zero, one = min(self.zero, float(values.min())), max(self.one, float(values.max()))
        if (zero, one) == (self.zero, self.one):
            return self
        note = "; ".join(filter(None, [self.note, "curve: widened to the curves' range"]))
        return Normalization(self.task, self.rule, zero, one, self.reference, note)


# --------------------------------------------------------------------- the reference files
def reference_label(name: str) -> str:
    """How messages name a reference file: ``pome_cli/reference_scores/<name>``."""
    return f"pome_cli/{REFERENCE_DIR}/{name}"


def reference_text(name: str) -> str:
    """The text of the reference file ``name`` (package data of ``pome_cli``)."""
    return resources.files("pome_cli").joinpath(REFERENCE_DIR, name).read_text()


def _number(label: str, line: int, raw: str, column: str, value: str | None,
            parse: Callable[[str], float] = float) -> float:
    """``value`` of ``column`` parsed, or :class:`UserError` naming the file and row."""
    if value is None or not value.strip():
        raise UserError(f"{label} line {line} ({raw!r}): no {column}")
    try:
        number = parse(value)
    except ValueError:
        number = math.nan
    if not math.isfinite(number):
        raise UserError(f"{label} line {line} ({raw!r}): {column} {value!r} is not a finite "
                        "number")
    return number


def read_reference(name: str, key: str, columns: Sequence[str],
                   ints: Sequence[str] = ()) -> dict[str, tuple[dict[str, float], int, str]]:
    """``{id: ({column: number}, line, raw row)}`` of a reference file: its ``key`` column
    names the row, ``columns`` are numbers (``ints`` among them whole numbers). A missing
    header column, a row with a missing or extra field, a value that is not a finite number
    or an id seen twice is a :class:`UserError` naming the file and the row."""
    label = reference_label(name)
    try:
        text = reference_text(name)
    except (FileNotFoundError, OSError) as exc:
        raise UserError(f"{label}: cannot be read ({exc.__class__.__name__})") from exc
    lines = text.splitlines()
    reader = csv.DictReader(io.StringIO(text))
    expected = [key, *columns]
    missing = [c for c in expected if c not in (reader.fieldnames or [])]
    if missing:
        raise UserError(f"{label} line 1: the header lacks {', '.join(missing)} (expected "
                        f"columns {','.join(expected)})")
    out: dict[str, tuple[dict[str, float], int, str]] = {}
    for row in reader:
        line = reader.line_num
        raw = lines[line - 1] if 0 < line <= len(lines) else ""
        if None in row or any(v is None for v in row.values()):
            raise UserError(f"{label} line {line} ({raw!r}): expected {len(reader.fieldnames)} "
                            f"fields ({','.join(reader.fieldnames)})")
        ident = row[key].strip()
        if not ident:
            raise UserError(f"{label} line {line} ({raw!r}): no {key}")
        if ident in out:
            raise UserError(f"{label} line {line} ({raw!r}): {ident} is also on line "
                            f"{out[ident][1]}")
        values = {c: _number(label, line, raw, c, row[c], int if c in ints else float)
                  for c in columns}
        out[ident] = (values, line, raw)
    return out


def _check_order(name: str, rows: dict[str, tuple[dict[str, float], int, str]], zero: str,
                 one: str) -> None:
    """:class:`UserError` for a row whose ``one`` column is not above its ``zero`` column."""
    for values, line, raw in rows.values():
        if not values[one] > values[zero]:
            raise UserError(f"{reference_label(name)} line {line} ({raw!r}): {one} "
                            f"{values[one]:g} is not above {zero} {values[zero]:g}")


@cache
def atari_random_human() -> dict[str, tuple[float, float]]:
    """``{game: (random, human)}`` of the paper's Atari games, as shipped (every one of the
    49 games has its row)."""
    from pome_cli.runs.env_ids import paper_games

    rows = read_reference(ATARI_FILE, "game", ("random", "human"))
    _check_order(ATARI_FILE, rows, "random", "human")
    absent = [g for g in paper_games() if g not in rows]
    if absent:
        raise UserError(f"{reference_label(ATARI_FILE)}: no row for {', '.join(absent)} (the "
                        f"file has a row for each of the paper's {len(paper_games())} games)")
    return {game: (v["random"], v["human"]) for game, (v, _, _) in rows.items()}


@cache
def d4rl_random_expert() -> dict[str, tuple[float, float]]:
    """``{env id: (random, expert)}``: D4RL's reference scores of the MuJoCo tasks."""
    rows = read_reference(D4RL_FILE, "env", ("random", "expert"))
    _check_order(D4RL_FILE, rows, "random", "expert")
    return {env: (v["random"], v["expert"]) for env, (v, _, _) in rows.items()}


@cache
def random_scores() -> dict[str, RandomScore]:
    """``{env id: RandomScore}`` of the tasks ``bench/random_scores.py`` measured, as shipped."""
    rows = read_reference(RANDOM_FILE, "env", ("random_score", "episodes", "seed"),
                          ints=("episodes", "seed"))
    return {env: RandomScore(v["random_score"], int(v["episodes"]), int(v["seed"]))
            for env, (v, _, _) in rows.items()}


@cache
def minatar_upper() -> dict[str, tuple[RandomScore, float]]:
    """``{env id: (random score, upper reference)}`` of the MinAtar games with a frozen upper
    reference; each needs its measured random score, below the upper reference."""
    measured = random_scores()
    out = {}
    for env, (values, line, raw) in read_reference(UPPER_FILE, "env", ("upper",)).items():
        random = measured.get(env)
        if random is None:
            raise UserError(f"{reference_label(RANDOM_FILE)}: no row for {env} (the random "
                            f"score under its upper reference, {reference_label(UPPER_FILE)} "
                            f"line {line})")
        if not values["upper"] > random.score:
            raise UserError(f"{reference_label(UPPER_FILE)} line {line} ({raw!r}): upper "
                            f"{values['upper']:g} is not above the random score "
                            f"{random.score:g}")
        out[env] = (random, values["upper"])
    return out


def clear_caches() -> None:
    """Forgets the reference files read so far (the next look-up reads them again)."""
    for reader in (atari_random_human, d4rl_random_expert, random_scores, minatar_upper):
        reader.cache_clear()


# ------------------------------------------------------------------------- the rules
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


def _measured(random: RandomScore) -> str:
    return f"random: mean of {random.episodes} episodes, seed {random.seed}"


def fixed_normalization(task: str, env_ids: Iterable[str | None] = ()) -> Normalization | None:
    """The task's normalisation by fixed references (``human``, ``random-expert`` or
    ``random-upper``), or ``None`` when the reference files have none for it."""
    ref = reference_id(task, env_ids)
    atari = atari_random_human()
    if ref in atari:
        random, human = atari[ref]
        return Normalization(task, "human", random, human, ref)
    d4rl = d4rl_random_expert()
    if ref in d4rl:
        random, expert = d4rl[ref]
        return Normalization(task, "random-expert", random, expert, ref)
    upper = minatar_upper()
    if ref in upper:
        measured, one = upper[ref]
        return Normalization(task, "random-upper", measured.score, one, ref,
                             _measured(measured))
    return None


def normalization(task: str, finals: Sequence[float],
                  env_ids: Iterable[str | None] = ()) -> Normalization:
    """The task's :class:`Normalization` by the first rule that applies (see the module),
    ``finals`` the final scores of the report's finished runs on it (used only by the
    fallbacks, for a task without fixed references)."""
    env_ids = list(env_ids)
    fixed = fixed_normalization(task, env_ids)
    if fixed is not None:
        return fixed
    ref = reference_id(task, env_ids)
    seen = [f for f in finals if math.isfinite(f)]
    best = max(seen, default=float("nan"))
    worst = min(seen, default=float("nan"))
    measured = random_scores().get(ref)
    note = ""
    if measured is not None:
        if best > measured.score:
            return Normalization(task, "random-best", measured.score, best, ref,
                                 _measured(measured))
        note = f"no run beats the random score {measured.score:.4g}"
    if not best > worst:
        note = "; ".join(filter(None, [note, "no spread of final scores: not normalised"]))
    return Normalization(task, "worst-best", worst, best, "", note)


def task_normalizations(finals: dict[str, list[float]],
                        env_ids: dict[str, list[str | None]]) -> dict[str, Normalization]:
    """:func:`normalization` of each task of ``finals`` (``{task: final scores}``)."""
    return {task: normalization(task, scores, env_ids.get(task, ()))
            for task, scores in finals.items()}
