"""``pome report``: a sweep's final scores over seeds, with interval estimates, next to the
paper's tables.

* :mod:`.reading`: the runs, found in sweep directories or committed result folders; a seed's
  final score is the mean raw score of its last :data:`LAST_GAMES` finished games.
* :mod:`.statistics`: per (env, preset) the mean over the finished seeds and its standard
  error, win counts and the relative improvement over the env's baseline (its preset with
  ``pome.target = model_free``), the rolling learning curves.
* :mod:`.intervals` (with rliable): bootstrap CIs of each mean; IQM and mean of normalised
  scores across tasks; P(X > Y) over the baseline; a performance profile and an IQM curve.
* :mod:`.normalization`: how a task's scores are normalised (fixed references shipped in
  ``pome_cli/reference_scores``, else the report's min-max); :mod:`.reference`: the paper's
  Tables 1 and 2 (``pome_cli/paper_data``).
* :mod:`.logged`: ``--metric NAME``, a logged column of ``metrics.csv`` over agent steps per
  task and preset (mean over seeds and a t-interval).
* :mod:`.provenance`: per preset, the commits and versions its runs recorded, and a warning
  where they mix.
* :mod:`.tables`, :mod:`.document`, :mod:`.plots`: ``report.md``, ``report.csv``,
  ``aggregates.csv`` and ``plots/``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pome_cli.experiments.report.document import render_markdown, summary_text
from pome_cli.experiments.report.intervals import (
    BOOTSTRAP_REPS,
    BOOTSTRAP_SEED,
    RLIABLE_HINT,
    Intervals,
    compute_intervals,
    load_rliable,
)
from pome_cli.experiments.report.logged import MetricCurve, MetricPlot, metric_plots
from pome_cli.experiments.report.plots import write_plots
from pome_cli.experiments.report.provenance import (
    PresetProvenance,
    mix_warnings,
    preset_provenance,
)
from pome_cli.experiments.report.reading import (
    BONUS_SIZE_COLUMNS,
    LAST_GAMES,
    RunData,
    SweepDirs,
    as_dirs,
    combined_runs,
    find_runs,
    read_bonus_size,
    read_episodes,
    refuse_gameless,
)
from pome_cli.experiments.report.reference import (
    COLUMN_LABELS,
    PAPER_CHOICES,
    PAPER_TABLES,
    PRESET_COLUMNS,
    check_paper_choice,
    paper_columns,
    paper_table,
    paper_win_counts,
)
from pome_cli.experiments.report.statistics import (
    Cell,
    build_cells,
    env_order,
    mean_se,
    relative_improvement,
    win_counts,
)
from pome_cli.experiments.report.tables import aggregates_csv_text, csv_text, markdown_table
from pome_cli.runs.errors import UserError

__all__ = [
    "BONUS_SIZE_COLUMNS",
    "BOOTSTRAP_REPS",
    "BOOTSTRAP_SEED",
    "COLUMN_LABELS",
    "LAST_GAMES",
    "PAPER_CHOICES",
    "PAPER_TABLES",
    "PRESET_COLUMNS",
    "Cell",
    "Intervals",
    "MetricCurve",
    "MetricPlot",
    "Report",
    "RunData",
    "SweepDirs",
    "build_cells",
    "build_report",
    "combined_runs",
    "csv_text",
    "find_runs",
    "markdown_table",
    "mean_se",
    "paper_columns",
    "paper_table",
    "paper_win_counts",
    "parse_comparisons",
    "read_bonus_size",
    "read_episodes",
    "relative_improvement",
    "select_runs",
    "win_counts",
    "write_report",
]


@dataclass
class Report:
    """Everything ``pome report`` writes, and the text it prints."""

    cells: list[Cell]
    runs: list[RunData]
    wins: list[str]
    paper_wins: list[str]
    columns: dict[str, str]
    intervals: Intervals | None = None
    """The interval estimates; ``None`` without rliable."""
    metrics: list[MetricPlot] = field(default_factory=list)
    """The curves of the logged metrics asked for (``--metric``)."""
    provenance: list[PresetProvenance] = field(default_factory=list)
    """Per preset, the commits, versions, CPUs and devices its runs recorded."""
    files: list[Path] = field(default_factory=list)
    text: str = ""


def build_report(sweep_dirs: SweepDirs, paper: str = "auto", *, reps: int | None = None,
                 seed: int | None = None, metrics: Sequence[str] = (),
                 compare: Sequence[str] = (), presets: Sequence[str] = (),
                 envs: Sequence[str] = ()) -> Report:
    """Reads one or more sweep directories and computes the report (writes nothing).

    ``reps`` and ``seed`` of the bootstraps default to :data:`BOOTSTRAP_REPS` and
    :data:`BOOTSTRAP_SEED`. Without rliable, one warning on stderr and no intervals.
    ``metrics``: columns of the runs' ``metrics.csv`` to draw over agent steps; one that no
    run logged is a :class:`UserError`. ``compare``: ``"X:Y"`` pairs of presets whose
    P(X > Y) the report adds (:func:`parse_comparisons`). ``presets`` and ``envs``: only
    the runs of these presets and on these envs are reported (:func:`select_runs`; empty:
    all).
    """
    check_paper_choice(paper)
    dirs = as_dirs(sweep_dirs)
    runs, order = select_runs(*combined_runs(dirs), presets=presets, envs=envs)
    refuse_gameless(runs, dirs)
    envs = env_order({r.env for r in runs})
    columns = paper_columns(paper, order)
    if paper == "auto" and not any(e in paper_table("table1") for e in envs):
        columns = {}
    cells = build_cells(runs, order, columns)
    comparisons = parse_comparisons(compare, order)
    plots = metric_plots(cells, runs, metrics)
    rly = load_rliable()
    if rly is None:
        print("warning: rliable is not installed, so the report has no interval estimates: "
              f"{RLIABLE_HINT}", file=sys.stderr)
        intervals = None
    else:
        intervals = compute_intervals(rly, cells, order, reps=reps, seed=seed,
                                      comparisons=comparisons)
    provenance = preset_provenance(runs, order)
    for line in mix_warnings(provenance):
        print(f"warning: {line}", file=sys.stderr)
    return Report(cells, runs, win_counts(cells), paper_win_counts(columns, envs), columns,
                  intervals, plots, provenance)


def select_runs(
    runs: list[RunData], order: list[str], *, presets: Sequence[str] = (),
    envs: Sequence[str] = (),
) -> tuple[list[RunData], list[str]]:
    """The runs of the chosen presets on the chosen envs, and the presets' order in the
    report (either empty: all of them). The aggregates then span the tasks that every chosen
    preset has among the chosen envs.

    Raises:
        UserError: a chosen preset or env has no run in the directories.
    """
    if presets:
        unknown = [p for p in presets if p not in order]
        if unknown:
            raise UserError(f"--presets: no run of {', '.join(unknown)} in the report's "
                            f"directories; their presets are {', '.join(order)}")
        chosen = set(presets)
        runs, order = [r for r in runs if r.preset in chosen], [p for p in order if p in chosen]
    if envs:
        have = env_order({r.env for r in runs})
        wanted = {e: _report_env(e, have) for e in envs}
        unknown = [e for e, name in wanted.items() if name is None]
        if unknown:
            raise UserError(f"--envs: no run on {', '.join(unknown)} in the report's "
                            f"directories; their envs are {', '.join(have)}")
        runs = [r for r in runs if r.env in wanted.values()]
        order = [p for p in order if any(r.preset == p for r in runs)]
    return runs, order


def _report_env(name: str, have: Sequence[str]) -> str | None:
    """The report's name of an env given as on the command line (``MinAtar/Breakout-v1``
    is the report's ``MinAtar-Breakout``, ``BreakoutNoFrameskip-v4`` its ``Breakout``), or
    ``None`` when no run is on it."""
    from pome_cli.runs.env_ids import canonical_env_id, display_minatar, minatar_id

    names = [name, canonical_env_id(name), name.replace("/", "-")]
    minatar = minatar_id(name)
    if minatar is not None:
        names.append(display_minatar(minatar))
    return next((n for n in names if n in have), None)


def parse_comparisons(compare: Sequence[str], presets: Sequence[str]) -> list[tuple[str, str]]:
    """``"X:Y"`` strings as ``(X, Y)`` pairs of two different presets of the report.

    Raises:
        UserError: one is not ``X:Y``, names a preset not in the report, or the same twice.
    """
    pairs = []
    for item in compare:
        x, sep, y = (part.strip() for part in item.partition(":"))
        if not sep or not x or not y:
            raise UserError(f"--compare {item!r}: expected X:Y, two presets of the report "
                            f"(e.g. {':'.join(list(presets)[:2]) or 'mujoco-pome:mujoco-ppo'})")
        unknown = [p for p in (x, y) if p not in presets]
        if unknown:
            raise UserError(f"--compare {item}: no run of {', '.join(unknown)} in the report; "
                            f"its presets are {', '.join(presets)}")
        if x == y:
            raise UserError(f"--compare {item}: X and Y are the same preset")
        pairs.append((x, y))
    return pairs


def write_report(sweep_dirs: SweepDirs, *, paper: str = "auto", out: Path | None = None,
                 reps: int | None = None, seed: int | None = None,
                 metrics: Sequence[str] = (), compare: Sequence[str] = (),
                 presets: Sequence[str] = (), envs: Sequence[str] = ()) -> Report:
    """``pome report``: writes report.md, report.csv, aggregates.csv (with rliable) and the
    plots (``metrics``: also one of each of these logged columns); returns the report.

    ``out`` defaults to the directory when there is one; several need it. Nothing is written
    when the input is refused (:class:`UserError`), and each file is written atomically.
    """
    from pome_cli.runs.checkpoint import atomic_write_text

    dirs = as_dirs(sweep_dirs)
    if out is None and len(dirs) > 1:
        raise UserError("a report of several directories needs --out (where report.md goes)")
    report = build_report(dirs, paper, reps=reps, seed=seed, metrics=metrics, compare=compare,
                          presets=presets, envs=envs)
    out = Path(out) if out is not None else dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(report.cells, out, report.intervals, report.metrics, reps=reps,
                        seed=seed)
    atomic_write_text(out / "report.md", render_markdown(report, dirs, plots, out))
    atomic_write_text(out / "report.csv", csv_text(report.cells, report.intervals))
    report.files = [out / "report.md", out / "report.csv"]
    if report.intervals is not None:
        atomic_write_text(out / "aggregates.csv", aggregates_csv_text(report.intervals))
        report.files.append(out / "aggregates.csv")
    report.files += plots
    report.text = summary_text(report)
    return report
