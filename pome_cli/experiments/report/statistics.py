"""The report's point statistics: per (env, preset) the mean final score over the finished
seeds and its standard error, each preset against its env's baseline (win counts, relative
improvement), and the rolling learning curves with their bands over seeds.

* For each (env, preset): the mean over the finished seeds, the standard error
  ``std(ddof=1) / sqrt(n)`` (undefined with one seed). Runs that are not finished
  (incomplete, running, failed) are kept apart and never averaged in.
* The baseline of an env is its preset with ``pome.target = model_free``; every other preset
  is compared with it: win counts "A > B on W of N", and the relative improvement
  ``100 · (A − B) / max(|B|, 1)`` in percent (the floor of 1 keeps games whose baseline
  scores 0 finite).
* The learning curves: per seed the mean score of its last 100 games at each step of a common
  grid; over seeds their mean and a 95 % percentile bootstrap CI (the seeds resampled at each
  step, :data:`~pome_cli.experiments.report.bootstrap.BOOTSTRAP_REPS` replications, a NumPy
  generator seeded with the report's bootstrap seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pome_cli.experiments.report.bootstrap import BOOTSTRAP_REPS, BOOTSTRAP_SEED, CONFIDENCE
from pome_cli.experiments.report.reading import LAST_GAMES, RunData
from pome_cli.experiments.report.reference import PRESET_COLUMNS, paper_table

CURVE_POINTS = 50
"""Points of the common step grid of the learning curves."""


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1)/sqrt(n)`` (NaN s.e. with fewer than 2)."""
    if not values:
        return float("nan"), float("nan")
    arr = np.asarray(values, float)
    se = float(np.std(arr, ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else float("nan")
    return float(np.mean(arr)), se


def relative_improvement(value: float, baseline: float) -> float:
    """``100 · (value − baseline) / max(|baseline|, 1)``: percent over the baseline."""
    return 100.0 * (value - baseline) / max(abs(baseline), 1.0)


@dataclass
class Cell:
    """One (env, preset) row of the report."""

    env: str
    preset: str
    target: str | None
    finished: list[RunData]
    """The finished runs, by seed."""
    others: list[RunData]
    """The runs not finished, by seed."""
    baseline: str | None = None
    paper_column: str | None = None
    paper: float = float("nan")
    paper_ppo: float = float("nan")

    @property
    def scored(self) -> list[RunData]:
        """The finished runs that finished a game (those with a final score), by seed."""
        return [r for r in self.finished if math.isfinite(r.final_score)]

    @property
    def seeds(self) -> list[float]:
        """Final scores of the finished seeds that finished a game (the others have none)."""
        return [r.final_score for r in self.scored]

    @property
    def gameless(self) -> int:
        """Finished seeds without a single finished game."""
        return len(self.finished) - len(self.seeds)

    @property
    def mean(self) -> float:
        return mean_se(self.seeds)[0]

    @property
    def se(self) -> float:
        return mean_se(self.seeds)[1]


def env_order(envs: set[str]) -> list[str]:
    """The envs in the report's order: the paper's games in its tables' order, then the rest
    sorted."""
    from pome_cli.envs.factory import paper_games

    games = [g for g in paper_games() if g in envs]
    return games + sorted(envs - set(games))


def build_cells(runs: list[RunData], preset_order: list[str],
                columns: dict[str, str]) -> list[Cell]:
    """The (env, preset) rows, each with its baseline preset and paper numbers."""
    cells: list[Cell] = []
    for env in env_order({r.env for r in runs}):
        here = [r for r in runs if r.env == env]
        row: list[Cell] = []
        for preset in preset_order:
            mine = [r for r in here if r.preset == preset]
            if not mine:
                continue
            target = next((r.target for r in mine if r.target), None)
            row.append(Cell(env, preset, target,
                            sorted((r for r in mine if r.status == "finished"),
                                   key=lambda r: r.seed),
                            sorted((r for r in mine if r.status != "finished"),
                                   key=lambda r: r.seed)))
        baseline = next((c.preset for c in row if c.target == "model_free"), None)
        for cell in row:
            cell.baseline = baseline if cell.preset != baseline else None
            _add_paper(cell, columns)
        cells.extend(row)
    return cells


def _add_paper(cell: Cell, columns: dict[str, str]) -> None:
    """Sets the cell's paper column and numbers, when the paper has them."""
    column = PRESET_COLUMNS.get(cell.preset)
    if column is None or column not in columns:
        return
    table = paper_table(columns[column])
    if cell.env not in table:
        return
    cell.paper_column = column
    cell.paper = table[cell.env][column]
    cell.paper_ppo = table[cell.env]["ppo"]


def win_counts(cells: list[Cell]) -> list[str]:
    """"A > B on W of N" for each preset A against its env's baseline B (finished only)."""
    by_env = {(c.env, c.preset): c for c in cells}
    tally: dict[tuple[str, str], list[int]] = {}
    for cell in cells:
        if cell.baseline is None or not cell.finished:
            continue
        base = by_env[(cell.env, cell.baseline)]
        if not (math.isfinite(cell.mean) and math.isfinite(base.mean)):
            continue
        counts = tally.setdefault((cell.preset, cell.baseline), [0, 0, 0])
        counts[0] += int(cell.mean > base.mean)
        counts[1] += 1
        counts[2] += int(cell.mean == base.mean)
    return [f"{a} > {b} on {w} of {n}" + (f" ({t} tied)" if t else "")
            for (a, b), (w, n, t) in tally.items()]


def improvement(cell: Cell, by_key: dict[tuple[str, str], Cell]) -> float:
    """The cell's :func:`relative_improvement` over its env's baseline (NaN without one)."""
    if cell.baseline is None:
        return float("nan")
    base = by_key[(cell.env, cell.baseline)]
    if not (math.isfinite(cell.mean) and math.isfinite(base.mean)):
        return float("nan")
    return relative_improvement(cell.mean, base.mean)


def paper_improvement(cell: Cell) -> float:
    """The paper's :func:`relative_improvement` of the cell's column over its PPO column."""
    if cell.paper_column in (None, "ppo"):
        return float("nan")
    return relative_improvement(cell.paper, cell.paper_ppo)


def rolling_curve(run: RunData, grid: np.ndarray) -> np.ndarray:
    """At each grid step: the mean score of the last 100 games finished by then (or NaN)."""
    order = np.argsort(run.episode_steps, kind="stable")
    steps, scores = run.episode_steps[order], run.scores[order]
    cum = np.concatenate([[0.0], np.cumsum(scores)])
    end = np.searchsorted(steps, grid, side="right")
    start = np.maximum(0, end - LAST_GAMES)
    count = end - start
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (cum[end] - cum[start]) / np.maximum(count, 1), np.nan)


def seed_band(curves: np.ndarray, reps: int, seed: int,
              confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and its percentile-bootstrap CI at each point of a seeds × points
    array: at each point, the seeds with a value there (NaN: none yet) are resampled with
    replacement ``reps`` times, and the band is the ``(1 ∓ confidence) / 2`` quantiles of the
    resampled means. The draws come from ``numpy.random.default_rng(seed)``, point after
    point, so the band is the same on every call. NaN band where fewer than 2 seeds have a
    value (nothing to resample), NaN mean where none has."""
    curves = np.atleast_2d(np.asarray(curves, float))
    rng = np.random.default_rng(seed)
    points = curves.shape[1]
    mean, lo, hi = (np.full(points, np.nan) for _ in range(3))
    tails = 100.0 * np.array([(1.0 - confidence) / 2, (1.0 + confidence) / 2])
    for j in range(points):
        values = curves[np.isfinite(curves[:, j]), j]
        if len(values) == 0:
            continue
        mean[j] = values.mean()
        if len(values) < 2:
            continue
        means = values[rng.integers(0, len(values), size=(reps, len(values)))].mean(axis=1)
        lo[j], hi[j] = np.percentile(means, tails)
    return mean, lo, hi


def curve_band(runs: list[RunData], grid: np.ndarray, reps: int = BOOTSTRAP_REPS,
               seed: int = BOOTSTRAP_SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds of :func:`rolling_curve` at each grid step and its 95 % percentile
    bootstrap CI over seeds (:func:`seed_band`)."""
    return seed_band(np.stack([rolling_curve(r, grid) for r in runs]), reps, seed)
