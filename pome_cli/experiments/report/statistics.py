"""The report's point statistics: per (env, preset) the mean final score over the finished
seeds and its standard error, each preset against its env's baseline (win counts, relative
improvement), and the rolling learning curves.

* For each (env, preset): the mean over the finished seeds, the standard error
  ``std(ddof=1) / sqrt(n)`` (undefined with one seed). Runs that are not finished
  (incomplete, running, failed) are kept apart and never averaged in.
* The baseline of an env is its preset with ``pome.target = model_free``; every other preset
  is compared with it: win counts "A > B on W of N", and the relative improvement
  ``100 · (A − B) / max(|B|, 1)`` in percent (the floor of 1 keeps games whose baseline
  scores 0 finite).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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


def curve_stats(runs: list[RunData], grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over seeds of :func:`rolling_curve` (NaN where undefined)."""
    curves = np.stack([rolling_curve(r, grid) for r in runs])
    n = np.sum(np.isfinite(curves), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = np.nansum(curves, axis=0)
        mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
        dev = np.nansum((curves - mean) ** 2, axis=0)
        se = np.where(n > 1, np.sqrt(dev / np.maximum(n - 1, 1)) / np.sqrt(np.maximum(n, 1)),
                      np.nan)
    return mean, se
