"""Interval estimates with rliable (Agarwal et al., "Deep Reinforcement Learning at the Edge of
the Statistical Precipice", NeurIPS 2021), when it is installed (the ``sweep`` extra).

All intervals are 95 % percentile bootstrap confidence intervals of :data:`BOOTSTRAP_REPS`
replications, seeded with :data:`BOOTSTRAP_SEED`; across tasks the bootstrap is stratified:
runs are resampled within each task, the tasks stay fixed.

* Per task and preset: the mean final score over the finished seeds (a seeds × 1 matrix,
  ``aggregate_mean``).
* Across tasks, on normalised scores (:mod:`~pome_cli.experiments.report.normalization`: fixed
  per-task references where they exist, so the bootstrap holds no constant of the report's
  runs; the report's min-max otherwise): the IQM and the mean of each preset, over the tasks
  where every compared preset has a finished seed (one task set for all), each preset with
  its first ``k`` finished seeds by seed number on every task, ``k`` its fewest finished seeds
  over those tasks (rliable needs a runs × tasks matrix).
* P(X > Y) of each preset X over its env's baseline Y (``pome.target = model_free``): the
  probability that a run of X scores above a run of Y on a task (ties count ½), averaged
  over the tasks where both have finished seeds, each with its own ``k``; its interval from
  rliable's independent stratified bootstrap of the two.
* A performance profile (the share of runs × tasks whose normalised score exceeds τ) and an
  IQM sample-efficiency curve (the IQM of the normalised rolling last-100-games score on a
  common step grid), with pointwise intervals; a task without fixed references is normalised
  on the curve by its map widened to the curve's range, so the curve stays within [0, 1].

The bootstrap itself (rliable's estimates, each seeded by itself, and the statistics they
resample) is :mod:`~pome_cli.experiments.report.bootstrap`; its names are importable from here
too.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pome_cli.experiments.report.bootstrap import (  # noqa: F401 (the report imports them from here)
    AGGREGATE_METRICS,
    BOOTSTRAP_REPS,
    BOOTSTRAP_SEED,
    CI_METHOD,
    CONFIDENCE,
    PROFILE_POINTS,
    RLIABLE_HINT,
    Estimate,
    Rliable,
    aggregate_scores,
    interval_estimate,
    load_rliable,
    mean_interval,
    pointwise_iqm,
    probability_of_improvement,
    profile_scores,
    seeded,
)
from pome_cli.experiments.report.normalization import Normalization, task_normalizations
from pome_cli.experiments.report.reading import RunData
from pome_cli.experiments.report.statistics import (
    CURVE_POINTS,
    Cell,
    env_order,
    rolling_curve,
)


@dataclass(frozen=True)
class TaskInterval:
    """The mean final score of one (env, preset) over its finished seeds, with its CI."""

    env: str
    preset: str
    seeds: tuple[int, ...]
    mean: Estimate
    """Without an interval with fewer than 2 seeds."""
    normalized: float
    """The mean's normalised score (NaN when the task has none)."""


@dataclass(frozen=True)
class Selection:
    """The runs of one preset an across-task estimate uses: on each task, its first ``k``
    finished seeds by seed number."""

    preset: str
    tasks: tuple[str, ...]
    k: int
    runs: dict[str, list[RunData]]
    """Per task, the ``k`` runs used."""
    left_out: dict[str, list[int]]
    """Per task, the finished seeds not used (only tasks with some)."""

    def scores(self) -> np.ndarray:
        """The raw final scores, ``k`` × tasks."""
        return np.array([[r.final_score for r in self.runs[t]] for t in self.tasks]).T

    def normalized(self, norms: dict[str, Normalization]) -> np.ndarray:
        """The normalised final scores, ``k`` × tasks."""
        raw = self.scores()
        return np.stack([norms[t](raw[:, i]) for i, t in enumerate(self.tasks)], axis=1)


@dataclass(frozen=True)
class Aggregate:
    """One aggregate (IQM or mean) of a preset's normalised scores across tasks."""

    preset: str
    metric: str
    estimate: Estimate
    selection: Selection


@dataclass(frozen=True)
class Improvement:
    """P(X > Y) of a preset X over its baseline Y, across the tasks both have."""

    preset: str
    baseline: str
    estimate: Estimate
    x: Selection
    y: Selection


@dataclass(frozen=True)
class Band:
    """A curve over x values with its pointwise confidence band."""

    x: np.ndarray
    y: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass
class Intervals:
    """Every interval estimate of a report."""

    reps: int
    seed: int
    normalizations: dict[str, Normalization]
    per_task: list[TaskInterval]
    presets: list[str]
    """The presets compared across tasks: those with a finished seed somewhere."""
    tasks: tuple[str, ...]
    """The tasks of the aggregates, performance profile and IQM curve."""
    left_out_tasks: dict[str, str]
    """The tasks not in :attr:`tasks`, and why."""
    aggregates: list[Aggregate] = field(default_factory=list)
    improvements: list[Improvement] = field(default_factory=list)
    profile: dict[str, Band] = field(default_factory=dict)
    """Per preset, the share of runs × tasks above τ (``x``: the τ grid)."""
    curve: dict[str, Band] = field(default_factory=dict)
    """Per preset, the IQM of the normalised rolling score (``x``: agent steps)."""
    curve_normalizations: dict[str, Normalization] = field(default_factory=dict)
    """Per task of :attr:`curve`, the map of its curve (:meth:`Normalization.widened`)."""

    @property
    def widened_tasks(self) -> list[str]:
        """The tasks whose curve map differs from their normalisation: no fixed reference,
        and a curve outside the final scores' range."""
        return [t for t, n in self.curve_normalizations.items()
                if n != self.normalizations.get(t)]

    def selection(self, preset: str) -> Selection | None:
        """The runs the aggregates of ``preset`` use."""
        return next((a.selection for a in self.aggregates if a.preset == preset), None)


# ------------------------------------------------------------------------- selection
def select(preset: str, cells: dict[str, Cell], tasks: Sequence[str]) -> Selection:
    """The first ``k`` finished seeds by seed number of ``preset`` on each task (``cells``: its
    cell per task), ``k`` its fewest finished seeds (with a game) over ``tasks``."""
    k = min(len(cells[t].scored) for t in tasks)
    runs = {t: cells[t].scored[:k] for t in tasks}
    left = {t: [r.seed for r in cells[t].scored[k:]] for t in tasks}
    return Selection(preset, tuple(tasks), k, runs, {t: s for t, s in left.items() if s})


def _scored_cells(cells: list[Cell]) -> dict[str, dict[str, Cell]]:
    """``{task: {preset: cell}}`` of the cells with a finished seed that finished a game."""
    out: dict[str, dict[str, Cell]] = {}
    for cell in cells:
        if cell.scored:
            out.setdefault(cell.env, {})[cell.preset] = cell
    return out


def normalizations(cells: list[Cell]) -> dict[str, Normalization]:
    """Each task's normalisation: by its fixed references where the reference files have
    them (then independent of the cells), else from the final scores of its finished runs
    (all presets)."""
    finals: dict[str, list[float]] = {}
    env_ids: dict[str, list[str | None]] = {}
    for cell in cells:
        finals.setdefault(cell.env, []).extend(cell.seeds)
        env_ids.setdefault(cell.env, []).extend(r.env_id for r in cell.finished + cell.others)
    return task_normalizations(finals, env_ids)


# ---------------------------------------------------------------------------- compute
def compute_intervals(rly: Rliable, cells: list[Cell], order: Sequence[str] = (), *,
                      reps: int | None = None, seed: int | None = None,
                      comparisons: Sequence[tuple[str, str]] = ()) -> Intervals:
    """Every interval estimate of the report's cells (see the module); presets in ``order``
    (the report's), any others after them. ``comparisons``: ``(X, Y)`` pairs of presets whose
    P(X > Y) is estimated besides each preset's over its env's baseline."""
    reps = BOOTSTRAP_REPS if reps is None else reps
    seed = BOOTSTRAP_SEED if seed is None else seed
    rank = {p: i for i, p in enumerate(order)}
    by_preset = sorted(cells, key=lambda c: rank.get(c.preset, len(rank)))  # stable
    norms = normalizations(cells)
    per_task = []
    for cell in cells:
        if cell.scored:
            mean = mean_interval(rly, cell.seeds, reps, seed)
            per_task.append(TaskInterval(cell.env, cell.preset, tuple(r.seed for r in cell.scored),
                                         mean, float(norms[cell.env](mean.point))))
    by_task = _scored_cells(cells)
    presets = list(dict.fromkeys(c.preset for c in by_preset if c.scored))
    tasks, left_out = [], {}
    for task in env_order(set(by_task)):
        missing = [p for p in presets if p not in by_task[task]]
        if missing:
            left_out[task] = "no finished seed of " + ", ".join(missing)
        elif not norms[task].defined:
            left_out[task] = "no normalised score (" + (norms[task].note or "no spread") + ")"
        else:
            tasks.append(task)
    out = Intervals(reps, seed, norms, per_task, presets, tuple(tasks), left_out)
    if tasks:
        selections = {p: select(p, {t: by_task[t][p] for t in tasks}, tasks) for p in presets}
        func = aggregate_scores(rly)
        for preset, chosen in selections.items():
            matrix = chosen.normalized(norms)
            if chosen.k < 2:  # one run per task: nothing to resample
                estimates = [Estimate(float(v)) for v in func(matrix)]
            else:
                point, ci = interval_estimate(rly, matrix, func, reps, seed)
                estimates = [Estimate(point[i], ci[0, i], ci[1, i])
                             for i in range(len(AGGREGATE_METRICS))]
            out.aggregates += [Aggregate(preset, metric, estimate, chosen)
                               for metric, estimate in zip(AGGREGATE_METRICS, estimates,
                                                           strict=True)]
        out.profile = performance_profiles(rly, selections, norms, reps, seed)
        out.curve, out.curve_normalizations = iqm_curves(rly, selections, norms, reps,
                                                         seed)
    out.improvements = improvements(rly, by_preset, by_task, reps, seed, comparisons)
    return out


def improvements(rly: Rliable, cells: list[Cell], by_task: dict[str, dict[str, Cell]],
                 reps: int, seed: int, comparisons: Sequence[tuple[str, str]] = ()
                 ) -> list[Improvement]:
    """P(X > Y) of each preset X over its baseline Y, and of each pair in ``comparisons``, on
    the tasks where both have finished seeds, with its independent stratified bootstrap
    CI."""
    pairs = list(dict.fromkeys((c.preset, c.baseline) for c in cells if c.baseline))
    chosen = set(comparisons)
    pairs += [pair for pair in dict.fromkeys(comparisons) if pair not in pairs]
    out = []
    for preset, baseline in pairs:
        tasks = [t for t in env_order(set(by_task))
                 if preset in by_task[t] and baseline in by_task[t]
                 and ((preset, baseline) in chosen
                      or by_task[t][preset].baseline == baseline)]
        if not tasks:
            continue
        x = select(preset, {t: by_task[t][preset] for t in tasks}, tasks)
        y = select(baseline, {t: by_task[t][baseline] for t in tasks}, tasks)
        if x.k < 2 and y.k < 2:  # one run each per task: nothing to resample
            estimate = Estimate(probability_of_improvement(x.scores(), y.scores()))
        else:
            point, ci = interval_estimate(rly, [x.scores(), y.scores()],
                                          probability_of_improvement, reps, seed)
            estimate = Estimate(point[0], ci[0, 0], ci[1, 0])
        out.append(Improvement(preset, baseline, estimate, x, y))
    return out


def performance_profiles(rly: Rliable, selections: dict[str, Selection],
                         norms: dict[str, Normalization], reps: int,
                         seed: int) -> dict[str, Band]:
    """Each preset's performance profile over a common τ grid spanning the normalised scores
    (and [0, 1]), by ``rly.library.create_performance_profile``, with its CI band."""
    scores = {p: s.normalized(norms) for p, s in selections.items()}
    every = np.concatenate([s.reshape(-1) for s in scores.values()])
    taus = np.linspace(min(0.0, float(every.min())), max(1.0, float(every.max())),
                       PROFILE_POINTS)
    out = {}
    for preset, matrix in scores.items():
        with seeded(seed):
            profiles, cis = rly.library.create_performance_profile(
                {preset: matrix}, taus, custom_profile_func=profile_scores, method=CI_METHOD,
                reps=reps, confidence_interval_size=CONFIDENCE)
        out[preset] = Band(taus, np.asarray(profiles[preset], float),
                           np.asarray(cis[preset][0], float), np.asarray(cis[preset][1], float))
    return out


def iqm_curves(rly: Rliable, selections: dict[str, Selection],
               norms: dict[str, Normalization], reps: int,
               seed: int) -> tuple[dict[str, Band], dict[str, Normalization]]:
    """Each preset's IQM of the normalised rolling last-100-games score at the points of a
    common step grid (up to the fewest steps any selected run reached; only points where
    every selected run has finished a game), with pointwise stratified-bootstrap CIs; and the
    map of each task's curve: its normalisation, widened for a task without fixed references
    to hold every point drawn on it (:meth:`Normalization.widened`: within [0, 1])."""
    top = min(r.steps for s in selections.values() for runs in s.runs.values() for r in runs)
    if top <= 0:
        return {}, {}
    grid = np.linspace(0, top, CURVE_POINTS + 1)[1:]
    raw = {preset: np.stack([np.stack([rolling_curve(r, grid) for r in chosen.runs[t]])
                             for t in chosen.tasks], axis=1)  # k × tasks × points
           for preset, chosen in selections.items()}
    keep = np.all([np.isfinite(v).all(axis=(0, 1)) for v in raw.values()], axis=0)
    if not keep.any():
        return {}, {}
    tasks = next(iter(selections.values())).tasks
    maps = {t: norms[t].widened(np.concatenate([v[:, i][:, keep].ravel()
                                                for v in raw.values()]))
            for i, t in enumerate(tasks)}
    out = {}
    for preset, curves in raw.items():
        normalized = np.stack([maps[t](curves[:, i][:, keep]) for i, t in enumerate(tasks)],
                              axis=1)
        point, ci = interval_estimate(rly, normalized, pointwise_iqm, reps, seed)
        out[preset] = Band(grid[keep], point, ci[0], ci[1])
    return out, maps
