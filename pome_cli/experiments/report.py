"""``pome report``: a sweep's final scores over seeds, next to the paper's tables.

* A seed's final score is the mean raw score of its last :data:`LAST_GAMES` finished games
  (fewer when fewer finished; the table says how many), as in the paper.
* For each (env, preset): the mean over the finished seeds, the standard error
  ``std(ddof=1) / sqrt(n)`` (undefined with one seed), the seeds and the steps reached.
  Runs that are not finished (incomplete, running, failed) are listed apart, with their
  steps, and never averaged in.
* The baseline of an env is its preset with ``pome.target = model_free``; every other preset
  is compared with it: win counts "A > B on W of N", and the relative improvement
  ``100 · (A − B) / max(|B|, 1)`` in percent (the floor of 1 keeps games whose baseline
  scores 0 finite).
* The paper's columns come from ``pome_cli/paper_data`` (Tables 1 and 2 of Pan et al.).
* Writes ``report.md``, ``report.csv`` and, with matplotlib, ``plots/curves_<env>.png``
  (mean ± s.e. over seeds of the last-100-games score against agent steps) and
  ``plots/relative_improvement.png``.

Runs are found and read through :mod:`pome_cli.runs` (their layout and state); of the sweep,
only its record (the plan's order, each run's state and error) and its lock (is it live?).
"""

from __future__ import annotations

import csv
import io
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pome_cli.runs.errors import UserError
from pome_cli.runs.formatting import exact, number, percent
from pome_cli.runs.layout import RunLayout, sweep_run_key, sweep_runs
from pome_cli.runs.run_state import run_progress

LAST_GAMES = 100
"""Finished games per seed in its final score (the paper's "last 100 episodes")."""
CURVE_POINTS = 50
"""Points of the common step grid of the learning curves."""
IMPROVEMENT_CAP = 200.0
"""Relative improvements beyond ±this many percent are drawn at the edge of the plot."""

PAPER_TABLES = {
    "table1": ("table1_ppo_vs_pome_decay.csv", "Table 1"),
    "table2": ("table2_ppo_modelbased_pome_nondecay.csv", "Table 2"),
}
PRESET_COLUMNS = {
    "atari-ppo": "ppo",
    "atari-decay": "pome_decay",
    "atari-nondecay": "pome_nondecay",
    "atari-model-based": "ppo_model_based",
}
"""Which paper column a preset reproduces."""
COLUMN_LABELS = {
    "ppo": "PPO",
    "pome_decay": "POME decay",
    "pome_nondecay": "POME non-decay",
    "ppo_model_based": "PPO model-based",
}
PAPER_CHOICES = ("auto", "table1", "table2", "none")


# ------------------------------------------------------------------------ paper data
@cache
def paper_table(name: str) -> dict[str, dict[str, float]]:
    """``{game: {column: score}}`` of one of the paper's tables, as shipped."""
    filename, _ = PAPER_TABLES[name]
    text = resources.files("pome_cli").joinpath(f"paper_data/{filename}").read_text()
    return {
        row["game"]: {k: float(v) for k, v in row.items() if k != "game"}
        for row in csv.DictReader(io.StringIO(text))
    }


def paper_columns(choice: str, presets: list[str]) -> dict[str, str]:
    """``{column: table}`` to show: those of ``choice``, or (auto) those the presets match."""
    if choice not in PAPER_CHOICES:
        raise UserError(f"--paper must be one of {', '.join(PAPER_CHOICES)}, got {choice!r}")
    if choice == "none":
        return {}
    tables = [choice] if choice != "auto" else list(PAPER_TABLES)
    wanted = {PRESET_COLUMNS[p] for p in presets if p in PRESET_COLUMNS}
    out: dict[str, str] = {}
    for table in tables:
        for column in next(iter(paper_table(table).values())):
            if column not in out and (choice != "auto" or column in wanted):
                out[column] = table
    return out


# --------------------------------------------------------------------------- the runs
@dataclass
class RunData:
    """One run of the sweep as found on disk."""

    preset: str
    env: str
    seed: int
    path: Path
    status: str
    """'finished', 'incomplete', 'running', 'failed' or 'missing' (never started)."""
    steps: int = 0
    total_steps: int | None = None
    target: str | None = None
    note: str = ""
    episode_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bonus_size: dict[str, float] = field(default_factory=dict)
    """The means over the run's iterations of :data:`BONUS_SIZE_COLUMNS` it logged."""

    @property
    def key(self) -> str:
        return sweep_run_key(self.preset, self.env, self.seed)

    @property
    def final_games(self) -> int:
        """Games in the final score: the last 100, or all when fewer finished."""
        return min(LAST_GAMES, len(self.scores))

    @property
    def final_score(self) -> float:
        """Mean raw score of the last 100 finished games (NaN without any)."""
        n = self.final_games
        return float(np.mean(self.scores[-n:])) if n else float("nan")


BONUS_SIZE_COLUMNS = {
    "pome/bonus_to_td_ratio": "mean\\|bonus\\| / mean\\|δ\\|",
    "pome/clip_share": "clip binds",
    "pome/reward_discrepancy": "\\|r̂ − r\\|",
    "pome/value_discrepancy": "γ\\|V(T̂) − V(s')\\|",
}
"""The bonus's size in ``metrics.csv`` and its column in the report."""


def read_bonus_size(path: Path) -> dict[str, float]:
    """The mean over iterations of each :data:`BONUS_SIZE_COLUMNS` column of the
    ``metrics.csv`` at ``path`` that has finite values (older runs have none)."""
    if not path.exists():
        return {}
    values: dict[str, list[float]] = {key: [] for key in BONUS_SIZE_COLUMNS}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            for key, seen in values.items():
                try:
                    value = float(row.get(key) or "nan")
                except ValueError:
                    continue
                if math.isfinite(value):
                    seen.append(value)
    return {key: float(np.mean(seen)) for key, seen in values.items() if seen}


def read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(global_step, score)`` of each finished game in ``path`` (a :attr:`RunLayout.episodes`
    file), as arrays; malformed rows are skipped."""
    steps: list[int] = []
    scores: list[float] = []
    if not path.exists():
        return np.zeros(0, np.int64), np.zeros(0)
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            try:
                step, score = int(float(row["global_step"])), float(row["score"])
            except (KeyError, TypeError, ValueError):
                continue
            steps.append(step)
            scores.append(score)
    return np.asarray(steps, np.int64), np.asarray(scores, float)


def _load_run(path: Path, preset: str, env: str, seed: int, state: str | None,
              error: str | None = None) -> RunData:
    from pome_cli.runs.run_dir import load_run_config

    layout = RunLayout(path)
    run = RunData(preset, env, seed, path, "incomplete")
    run.steps = run_progress(path)[0]
    try:
        cfg = load_run_config(path)
        run.total_steps = cfg.num_iterations * cfg.batch_size
        run.target = cfg.pome.target
    except UserError as exc:
        run.note = str(exc)
    run.episode_steps, run.scores = read_episodes(layout.episodes)
    run.bonus_size = read_bonus_size(layout.metrics)
    if layout.is_finished():
        run.status = "finished"
    elif (not layout.checkpoints.exists() and state is None and run.total_steps
          and run.steps >= run.total_steps):
        # A committed result folder (config.yaml and the CSVs, never checkpoints) whose
        # metrics reached the run's planned steps.
        run.status = "finished"
    elif state == "running":
        run.status = "running"
    elif state == "failed":
        run.status = "failed"
        run.note = error or run.note
    return run


def find_runs(sweep_dir: Path) -> tuple[list[RunData], list[str]]:
    """Every run of a sweep directory, and the preset order (the plan's when known).

    A run's env is its directory's name with an Atari game's spelling made canonical
    (:func:`~pome_cli.envs.factory.canonical_env_id`): a ``Seaquest-v4/`` or ``seaquest/``
    made by hand, or by an older version, is a run of ``Seaquest``, one row with the others.
    """
    from pome_cli.envs.factory import canonical_env_id
    from pome_cli.experiments.sweep.lock import is_locked
    from pome_cli.experiments.sweep.state import read_sweep_file

    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise UserError(f"{sweep_dir} is not a directory")
    record = read_sweep_file(sweep_dir)
    entries: dict[str, dict[str, Any]] = record["runs"] if record else {}
    live = is_locked(sweep_dir)
    runs: dict[str, RunData] = {}
    for preset, env, seed, path in sweep_runs(sweep_dir):
        key = sweep_run_key(preset, env, seed)
        entry = entries.get(key, {})
        state = entry.get("state")
        if state == "running" and not live:
            state = None
        runs[key] = _load_run(path, preset, canonical_env_id(env), seed, state,
                              entry.get("error"))
    for key, entry in entries.items():
        if key not in runs:
            status = "failed" if entry.get("state") == "failed" else "missing"
            runs[key] = RunData(entry["preset"], canonical_env_id(entry["env"]), int(entry["seed"]),
                                sweep_dir / key, status, total_steps=entry.get("total_steps"),
                                note=entry.get("error") or "")
    if not runs:
        raise UserError(
            f"no runs in {sweep_dir}: expected <preset>/<env>/seed<k>/ run directories "
            "(made by 'pome sweep')"
        )
    order = list(record["plan"]["presets"]) if record else []
    baselines = {r.preset for r in runs.values() if r.target == "model_free"}
    order += sorted({r.preset for r in runs.values()} - set(order),
                    key=lambda p: (p not in baselines, p))
    return list(runs.values()), order


# ------------------------------------------------------------------------ aggregation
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
    others: list[RunData]
    baseline: str | None = None
    paper_column: str | None = None
    paper: float = float("nan")
    paper_ppo: float = float("nan")

    @property
    def seeds(self) -> list[float]:
        """Final scores of the finished seeds that finished a game (the others have none)."""
        return [r.final_score for r in self.finished if math.isfinite(r.final_score)]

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


@dataclass
class Report:
    """Everything ``pome report`` writes, and the text it prints."""

    cells: list[Cell]
    runs: list[RunData]
    wins: list[str]
    paper_wins: list[str]
    columns: dict[str, str]
    files: list[Path] = field(default_factory=list)
    text: str = ""


def _env_order(envs: set[str]) -> list[str]:
    from pome_cli.envs.factory import paper_games

    games = [g for g in paper_games() if g in envs]
    return games + sorted(envs - set(games))


def build_cells(runs: list[RunData], preset_order: list[str],
                columns: dict[str, str]) -> list[Cell]:
    """The (env, preset) rows, each with its baseline preset and paper numbers."""
    cells: list[Cell] = []
    for env in _env_order({r.env for r in runs}):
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


def paper_win_counts(columns: dict[str, str], envs: list[str]) -> list[str]:
    """The paper's win counts over all its games, and over the games of this sweep."""
    lines = []
    for column, table_name in columns.items():
        if column == "ppo":
            continue
        table = paper_table(table_name)
        label = f"{COLUMN_LABELS[column]} > PPO"
        wins = sum(row[column] > row["ppo"] for row in table.values())
        line = f"{label} on {wins} of {len(table)} ({PAPER_TABLES[table_name][1]})"
        ours = [e for e in envs if e in table]
        if ours and len(ours) < len(table):
            here = sum(table[e][column] > table[e]["ppo"] for e in ours)
            line += f"; on the {len(ours)} games of this sweep: {here} of {len(ours)}"
        lines.append(line)
    return lines


# ----------------------------------------------------------------------------- output


def _steps(cell: Cell) -> str:
    steps = sorted({r.steps for r in cell.finished})
    if not steps:
        return "—"
    return f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}–{steps[-1]:,}"


def _games(cell: Cell) -> str:
    games = [r.final_games for r in cell.finished]
    if not games:
        return "—"
    return str(LAST_GAMES) if min(games) == LAST_GAMES else f"{min(games)} (fewest)"


def _improvement(cell: Cell, by_key: dict[tuple[str, str], Cell]) -> float:
    if cell.baseline is None:
        return float("nan")
    base = by_key[(cell.env, cell.baseline)]
    if not (math.isfinite(cell.mean) and math.isfinite(base.mean)):
        return float("nan")
    return relative_improvement(cell.mean, base.mean)


def _paper_improvement(cell: Cell) -> float:
    if cell.paper_column in (None, "ppo"):
        return float("nan")
    return relative_improvement(cell.paper, cell.paper_ppo)


def markdown_table(cells: list[Cell], columns: dict[str, str]) -> str:
    """The main table of ``report.md``."""
    by_key = {(c.env, c.preset): c for c in cells}
    head = ["env", "preset", "seeds", "final score", "s.e.", "steps", "games", "vs baseline"]
    if columns:
        head += ["paper", "paper vs PPO"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for c in cells:
        seeds = str(len(c.finished))
        if c.gameless:
            seeds += f" ({c.gameless} without a finished game)"
        if c.others:
            seeds += f" (+{len(c.others)} not finished)"
        improvement = _improvement(c, by_key)
        vs = "baseline" if c.target == "model_free" and c.baseline is None else (
            f"{percent(improvement)} vs {c.baseline}" if math.isfinite(improvement) else "—")
        row = [c.env, c.preset, seeds, number(c.mean), number(c.se), _steps(c), _games(c), vs]
        if columns:
            label = (f"{number(c.paper)} ({COLUMN_LABELS[c.paper_column]})" if c.paper_column
                     else "—")
            row += [label, percent(_paper_improvement(c))]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def bonus_size_table(cells: list[Cell]) -> str | None:
    """The bonus's size per env and preset (means over iterations, then over the finished
    seeds that logged it); ``None`` when no finished run logged it."""
    rows = []
    for c in cells:
        logged = [r for r in c.finished if r.bonus_size]
        if not logged:
            continue
        means = []
        for key in BONUS_SIZE_COLUMNS:
            seen = [r.bonus_size[key] for r in logged if key in r.bonus_size]
            means.append(f"{np.mean(seen):.4g}" if seen else "—")
        rows.append("| " + " | ".join([c.env, c.preset, str(len(logged)), *means]) + " |")
    if not rows:
        return None
    head = ["env", "preset", "seeds", *BONUS_SIZE_COLUMNS.values()]
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|",
                      *rows])


def unfinished_table(runs: list[RunData]) -> str:
    """The runs not averaged in, with their steps."""
    rest = sorted((r for r in runs if r.status != "finished"), key=lambda r: r.key)
    if not rest:
        return "Every run is finished."
    lines = ["| run | status | steps | note |", "|---|---|---|---|"]
    for r in rest:
        total = f" of {r.total_steps:,}" if r.total_steps else ""
        note = r.note.replace("|", "\\|")
        lines.append(f"| {r.key} | {r.status} | {r.steps:,}{total} | {note} |")
    return "\n".join(lines)


def csv_text(cells: list[Cell]) -> str:
    """``report.csv``: one row per (env, preset), numbers unrounded, empty for undefined."""
    by_key = {(c.env, c.preset): c for c in cells}

    def num(x: float | None) -> str:
        return exact(None if x is None else float(x), missing="")

    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([
        "env", "preset", "target", "baseline", "n_seeds", "n_not_finished", "mean", "se",
        "steps_min", "steps_max", "games_min", "seed_scores", "rel_improvement_pct",
        "paper_column", "paper", "paper_ppo", "paper_rel_improvement_pct",
    ])
    for c in cells:
        steps = [r.steps for r in c.finished]
        writer.writerow([
            c.env, c.preset, c.target or "", c.baseline or "", len(c.finished), len(c.others),
            num(c.mean), num(c.se), min(steps, default=""), max(steps, default=""),
            min((r.final_games for r in c.finished), default=""),
            ";".join(f"{r.seed}:{r.final_score!r}" for r in c.finished),
            num(_improvement(c, by_key)), c.paper_column or "", num(c.paper),
            num(c.paper_ppo), num(_paper_improvement(c)),
        ])
    return out.getvalue()


# ------------------------------------------------------------------------------ plots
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


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _figure_class() -> Any:
    """matplotlib's ``Figure`` (drawn without pyplot, so no backend is chosen for the
    process), or ``None`` without matplotlib."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        return None
    return Figure


def plot_curves(figure: Any, cells: list[Cell], env: str, path: Path) -> bool:
    """Learning curves of one env: one line per preset, mean ± s.e. over finished seeds."""
    mine = [c for c in cells if c.env == env and c.finished]
    if not mine:
        return False
    top = max(r.steps for c in mine for r in c.finished)
    grid = np.linspace(0, top, CURVE_POINTS + 1)[1:]
    fig = figure(figsize=(7, 4.2))
    ax = fig.subplots()
    for cell in mine:
        mean, se = curve_stats(cell.finished, grid)
        line = ax.plot(grid, mean, label=f"{cell.preset} ({len(cell.finished)} seeds)")[0]
        ax.fill_between(grid, mean - np.nan_to_num(se), mean + np.nan_to_num(se),
                        color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"score (mean of the last {LAST_GAMES} games)")
    ax.set_title(f"{env}: mean ± s.e. over seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def plot_improvement(figure: Any, cells: list[Cell], path: Path) -> bool:
    """Relative improvement of each non-baseline preset over its baseline, per env, sorted."""
    by_key = {(c.env, c.preset): c for c in cells}
    groups: dict[str, list[tuple[str, float, float]]] = {}
    for c in cells:
        value = _improvement(c, by_key)
        if math.isfinite(value):
            groups.setdefault(f"{c.preset} vs {c.baseline}", []).append(
                (c.env, value, _paper_improvement(c)))
    if not groups:
        return False
    heights = [max(1.6, 0.22 * len(g) + 0.9) for g in groups.values()]
    fig = figure(figsize=(7, sum(heights)))
    axes = fig.subplots(len(groups), 1, squeeze=False, gridspec_kw={"height_ratios": heights})
    for ax, (title, rows) in zip(axes[:, 0], groups.items(), strict=True):
        rows.sort(key=lambda row: row[1])
        y = np.arange(len(rows))
        values = np.array([v for _, v, _ in rows])
        shown = np.clip(values, -IMPROVEMENT_CAP, IMPROVEMENT_CAP)
        ax.barh(y, shown, color=np.where(values > 0, "tab:green", "tab:red"), label="ours")
        paper = np.array([p for _, _, p in rows])
        if np.isfinite(paper).any():
            ax.plot(np.clip(paper, -IMPROVEMENT_CAP, IMPROVEMENT_CAP), y, "k|",
                    markersize=9, label="paper")
            ax.legend(fontsize=7, loc="lower right")
        for yi, v, s in zip(y, values, shown, strict=True):
            if v != s:
                ax.text(s, yi, f" {v:+.0f}%", va="center", fontsize=6,
                        ha="left" if v > 0 else "right")
        ax.set_yticks(y, [env for env, _, _ in rows], fontsize=7)
        ax.axvline(0, color="black", linewidth=0.8)
        ax.set_xlabel("relative improvement, % = 100·(A − B)/max(|B|, 1)")
        ax.set_title(title, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def write_plots(cells: list[Cell], out: Path) -> list[Path]:
    """The PNGs of the report; none (with a warning) without matplotlib."""
    figure = _figure_class()
    if figure is None:
        print('warning: matplotlib is not installed, so no plots were written: '
              'pip install -e ".[sweep]"', file=sys.stderr)
        return []
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    files = []
    for env in dict.fromkeys(c.env for c in cells):
        path = plots / f"curves_{_safe(env)}.png"
        if plot_curves(figure, cells, env, path):
            files.append(path)
    path = plots / "relative_improvement.png"
    if plot_improvement(figure, cells, path):
        files.append(path)
    return files


# ---------------------------------------------------------------------------- report
SweepDirs = Path | str | Sequence[Path | str]
"""One sweep directory, or several whose runs one report combines."""


def _as_dirs(sweep_dirs: SweepDirs) -> list[Path]:
    if isinstance(sweep_dirs, (str, Path)):
        return [Path(sweep_dirs)]
    dirs = [Path(d) for d in sweep_dirs]
    if not dirs:
        raise UserError("no directory given")
    return dirs


def combined_runs(sweep_dirs: SweepDirs) -> tuple[list[RunData], list[str]]:
    """The runs of one or more sweep directories (or committed result folders) and the
    preset order: each directory's, in the order given, baselines first among the rest.

    The same (preset, env, seed) in two directories is refused: one report cannot say which
    of the two runs is the seed's.
    """
    dirs = _as_dirs(sweep_dirs)
    if len(dirs) == 1:
        return find_runs(dirs[0])
    runs: list[RunData] = []
    where: dict[str, Path] = {}
    order: list[str] = []
    for sweep_dir in dirs:
        found, found_order = find_runs(sweep_dir)
        for run in found:
            if run.key in where:
                raise UserError(
                    f"{run.key} is in both {where[run.key]} and {sweep_dir}: one report takes "
                    "each (preset, env, seed) once; leave one of the directories out"
                )
            where[run.key] = sweep_dir
            runs.append(run)
        order += [p for p in found_order if p not in order]
    baselines = {r.preset for r in runs if r.target == "model_free"}
    order.sort(key=lambda p: p not in baselines)  # stable: the given order within each group
    return runs, order


def build_report(sweep_dirs: SweepDirs, paper: str = "auto") -> Report:
    """Reads one or more sweep directories and computes the report (writes nothing)."""
    if paper not in PAPER_CHOICES:
        raise UserError(f"--paper must be one of {', '.join(PAPER_CHOICES)}, got {paper!r}")
    runs, order = combined_runs(sweep_dirs)
    envs = _env_order({r.env for r in runs})
    columns = paper_columns(paper, order)
    if paper == "auto" and not any(e in paper_table("table1") for e in envs):
        columns = {}
    cells = build_cells(runs, order, columns)
    return Report(cells, runs, win_counts(cells), paper_win_counts(columns, envs), columns)


def render_markdown(report: Report, sweep_dirs: SweepDirs, plots: list[Path], out: Path) -> str:
    """The text of ``report.md``."""
    finished = sum(r.status == "finished" for r in report.runs)
    names = ", ".join(d.as_posix() for d in _as_dirs(sweep_dirs))
    lines = [
        f"# Sweep report: {names}",
        "",
        f"{finished} of {len(report.runs)} runs finished. A seed's final score is the mean "
        f"raw score of its last {LAST_GAMES} finished games (fewer where fewer finished: "
        "see *games*, the fewest over the seeds); *final score* is the mean over the "
        "finished seeds and *s.e.* its standard error, std(ddof=1)/√n. *vs baseline*: "
        "100·(A − B)/max(|B|, 1) against the env's PPO preset (pome.target = model_free). "
        "Runs that are not finished are listed below and not averaged in.",
    ]
    if report.columns:
        tables = sorted({PAPER_TABLES[t][1] for t in report.columns.values()})
        lines += ["", f"*paper*: {' and '.join(tables)} of Pan et al., \"Policy Optimization "
                  "with Model-based Explorations\", AAAI 2019 (10M agent steps, mean of the last "
                  "100 episodes, 3 seeds), shipped in `pome_cli/paper_data/`."]
    lines += ["", markdown_table(report.cells, report.columns), "", "## Win counts", ""]
    lines += [f"- ours: {w}" for w in report.wins] or ["- ours: no preset with a baseline"]
    lines += [f"- paper: {w}" for w in report.paper_wins]
    bonus = bonus_size_table(report.cells)
    if bonus is not None:
        lines += ["", "## The bonus's size", "",
                  "Means over each run's iterations, then over its finished seeds: the mean "
                  "\\|bonus\\| over the mean \\|δ\\| of a rollout (at most α by the clip), the "
                  "share of samples where the clip binds (\\|ε − ε̄\\| > \\|δ\\|), and ε's "
                  "reward and value parts.", "", bonus]
    lines += ["", "## Runs not averaged in", "", unfinished_table(report.runs)]
    if plots:
        lines += ["", "## Plots", ""]
        lines += [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in plots]
    return "\n".join(lines) + "\n"


def write_report(sweep_dirs: SweepDirs, *, paper: str = "auto", out: Path | None = None) -> Report:
    """``pome report``: writes report.md, report.csv and the plots; returns the report.

    ``out`` defaults to the directory when there is one; several need it.
    """
    from pome_cli.runs.checkpoint import atomic_write_text

    dirs = _as_dirs(sweep_dirs)
    if out is None and len(dirs) > 1:
        raise UserError("a report of several directories needs --out (where report.md goes)")
    report = build_report(dirs, paper)
    out = Path(out) if out is not None else dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(report.cells, out)
    atomic_write_text(out / "report.md", render_markdown(report, dirs, plots, out))
    atomic_write_text(out / "report.csv", csv_text(report.cells))
    report.files = [out / "report.md", out / "report.csv", *plots]
    summary = [markdown_table(report.cells, report.columns), ""]
    summary += [f"ours:  {w}" for w in report.wins]
    summary += [f"paper: {w}" for w in report.paper_wins]
    unfinished = sum(r.status != "finished" for r in report.runs)
    if unfinished:
        summary.append(f"{unfinished} runs not finished (not averaged in): see report.md")
    summary.append("wrote " + ", ".join(str(p) for p in report.files))
    report.text = "\n".join(summary)
    return report
