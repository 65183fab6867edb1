"""The report's PNGs, drawn with ``matplotlib.figure.Figure`` (never pyplot, so no backend is
chosen for the process):

* ``curves_<env>.png``: the mean over seeds of the last-100-games score against agent steps,
  its 95 % percentile-bootstrap CI over seeds shaded (and said so in the legend);
* ``relative_improvement.png``: each preset's relative improvement over its baseline per env;
* with intervals, ``performance_profile.png`` (the share of runs × tasks above each normalised
  score τ) and ``iqm_curve.png`` (the IQM of normalised scores against agent steps, a task
  without fixed references on its curve's own range, which the plot names), each with its
  95 % CI band;
* per ``--metric`` NAME, ``metric_<NAME>.png`` (unsafe characters made ``_``): one panel per
  task, per preset the mean over seeds of the logged column against agent steps with its 95 %
  t-interval band (:mod:`~pome_cli.experiments.report.logged`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pome_cli.experiments.report.bootstrap import BOOTSTRAP_REPS, BOOTSTRAP_SEED
from pome_cli.experiments.report.intervals import Band, Intervals
from pome_cli.experiments.report.logged import METRIC_POINTS, MetricPlot
from pome_cli.experiments.report.reading import LAST_GAMES, safe_name
from pome_cli.experiments.report.statistics import (
    CURVE_POINTS,
    Cell,
    curve_band,
    improvement,
    paper_improvement,
)

IMPROVEMENT_CAP = 200.0
"""Relative improvements beyond ±this many percent are drawn at the edge of the plot."""


def figure_class() -> Any:
    """matplotlib's ``Figure`` (drawn without pyplot, so no backend is chosen for the
    process), or ``None`` without matplotlib."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        return None
    return Figure


CURVE_BAND_LABEL = "shaded: 95 % CI over seeds (percentile bootstrap)"
"""The legend entry of the learning curves' bands."""


def plot_curves(figure: Any, cells: list[Cell], env: str, path: Path, *,
                reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> bool:
    """Learning curves of one env: one line per preset, the mean over finished seeds with its
    95 % percentile-bootstrap CI over seeds (:func:`~.statistics.curve_band`) shaded."""
    from matplotlib.patches import Patch

    mine = [c for c in cells if c.env == env and c.finished]
    if not mine:
        return False
    top = max(r.steps for c in mine for r in c.finished)
    grid = np.linspace(0, top, CURVE_POINTS + 1)[1:]
    fig = figure(figsize=(7, 4.2))
    ax = fig.subplots()
    for cell in mine:
        mean, lo, hi = curve_band(cell.finished, grid, reps, seed)
        n = len(cell.finished)
        line = ax.plot(grid, mean, label=f"{cell.preset} ({n} seed{'s' if n != 1 else ''})")[0]
        banded = np.isfinite(lo) & np.isfinite(hi)
        ax.fill_between(grid, np.where(banded, lo, mean), np.where(banded, hi, mean),
                        where=banded, color=line.get_color(), alpha=0.2, linewidth=0)
    handles, _ = ax.get_legend_handles_labels()
    handles.append(Patch(color="grey", alpha=0.3, linewidth=0, label=CURVE_BAND_LABEL))
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"score (mean of the last {LAST_GAMES} games)")
    ax.set_title(f"{env}: mean over seeds, 95 % bootstrap CI ({reps:,} reps, seed {seed})",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def plot_improvement(figure: Any, cells: list[Cell], path: Path) -> bool:
    """Relative improvement of each non-baseline preset over its baseline, per env, sorted."""
    by_key = {(c.env, c.preset): c for c in cells}
    groups: dict[str, list[tuple[str, float, float]]] = {}
    for c in cells:
        value = improvement(c, by_key)
        if math.isfinite(value):
            groups.setdefault(f"{c.preset} vs {c.baseline}", []).append(
                (c.env, value, paper_improvement(c)))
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


def _plot_bands(figure: Any, bands: dict[str, Band], intervals: Intervals, path: Path, *,
                xlabel: str, ylabel: str, title: str) -> bool:
    """One line per preset with its CI band; the legend gives each preset's seeds per task."""
    if not bands:
        return False
    fig = figure(figsize=(7, 4.2))
    ax = fig.subplots()
    for preset, band in bands.items():
        chosen = intervals.selection(preset)
        k = (f" ({chosen.k} seed{'s' if chosen.k != 1 else ''} per task)" if chosen
             else "")
        line = ax.plot(band.x, band.y, label=preset + k)[0]
        ax.fill_between(band.x, band.lo, band.hi, color=line.get_color(), alpha=0.2,
                        linewidth=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def task_count(n: int) -> str:
    """``"1 task"``, ``"3 tasks"``."""
    return f"{n} task{'s' if n != 1 else ''}"


def plot_profile(figure: Any, intervals: Intervals, path: Path) -> bool:
    """The performance profiles of the presets, with their 95 % CI bands."""
    return _plot_bands(
        figure, intervals.profile, intervals, path, xlabel="normalised score τ",
        ylabel="fraction of runs with score > τ",
        title=f"Performance profile over {task_count(len(intervals.tasks))} (95% stratified "
              f"bootstrap CI, {intervals.reps} reps)")


def plot_iqm_curve(figure: Any, intervals: Intervals, path: Path) -> bool:
    """The IQM sample-efficiency curves of the presets, with their 95 % CI bands; the title
    names the tasks whose curve is normalised on its own range (no fixed reference)."""
    title = (f"IQM over {task_count(len(intervals.tasks))} (95% stratified bootstrap CI, "
             f"{intervals.reps} reps)")
    widened = intervals.widened_tasks
    if widened:
        title += (f"\n{', '.join(widened)}: no fixed reference, so normalised to the range "
                  "of the curves drawn (within [0, 1])")
    return _plot_bands(
        figure, intervals.curve, intervals, path, xlabel="agent steps",
        ylabel=f"IQM of normalised score (last {LAST_GAMES} games)", title=title)


PANEL_COLUMNS = 3
"""Panels per row of a metric's plot."""


def plot_metric(figure: Any, plot: MetricPlot, presets: list[str], path: Path) -> bool:
    """One logged metric: a panel per task, in each a line per preset (the mean over seeds)
    with its 95 % t-interval band; a preset has the same colour in every panel."""
    tasks = [t for t, curves in plot.curves.items() if curves]
    if not tasks:
        return False
    colour = {p: f"C{i % 10}" for i, p in enumerate(presets)}
    cols = min(PANEL_COLUMNS, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig = figure(figsize=(4.8 * cols, 3.6 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        for preset, curve in plot.curves[task].items():
            seeds = int(curve.seeds.max(initial=0))
            ax.plot(curve.x, curve.mean, color=colour.get(preset),
                    label=f"{preset} ({seeds} seed{'s' if seeds != 1 else ''})")
            ax.fill_between(curve.x, curve.lo, curve.hi, color=colour.get(preset), alpha=0.2,
                            linewidth=0)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("agent steps")
        ax.set_ylabel(plot.metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle(f"{plot.metric}: mean over seeds, 95% t-interval (up to {METRIC_POINTS} "
                 "step bins)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


def write_plots(cells: list[Cell], out: Path, intervals: Intervals | None = None,
                metrics: list[MetricPlot] | None = None, *, reps: int | None = None,
                seed: int | None = None) -> list[Path]:
    """The PNGs of the report (``metrics``: the ``--metric`` plots to draw; ``reps`` and
    ``seed``: the learning curves' bootstrap, by default :data:`BOOTSTRAP_REPS` and
    :data:`BOOTSTRAP_SEED`); none (with a warning) without matplotlib."""
    figure = figure_class()
    if figure is None:
        print('warning: matplotlib is not installed, so no plots were written: '
              'pip install -e ".[sweep]"', file=sys.stderr)
        return []
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    files = []
    for env in dict.fromkeys(c.env for c in cells):
        path = plots / f"curves_{safe_name(env)}.png"
        if plot_curves(figure, cells, env, path,
                       reps=BOOTSTRAP_REPS if reps is None else reps,
                       seed=BOOTSTRAP_SEED if seed is None else seed):
            files.append(path)
    path = plots / "relative_improvement.png"
    if plot_improvement(figure, cells, path):
        files.append(path)
    if intervals is not None:
        for name, draw in (("performance_profile.png", plot_profile),
                           ("iqm_curve.png", plot_iqm_curve)):
            if draw(figure, intervals, plots / name):
                files.append(plots / name)
    presets = list(dict.fromkeys(c.preset for c in cells))
    for plot in metrics or []:
        if plot_metric(figure, plot, presets, plots / plot.filename):
            files.append(plots / plot.filename)
    return files
