"""The text of ``report.md`` and the summary ``pome report`` prints."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pome_cli.experiments.report.intervals import (
    CI_METHOD,
    CONFIDENCE,
    RLIABLE_HINT,
    Intervals,
)
from pome_cli.experiments.report.logged import METRIC_POINTS
from pome_cli.experiments.report.provenance import provenance_section
from pome_cli.experiments.report.reading import LAST_GAMES, shown_path
from pome_cli.experiments.report.reference import PAPER_TABLES
from pome_cli.experiments.report.tables import (
    NORMALIZED_DIGITS,
    aggregate_table,
    bonus_size_table,
    improvement_table,
    improvement_task_lines,
    interval,
    left_out_seed_lines,
    markdown_table,
    normalization_table,
    per_task_table,
    reference_line,
    rule_lines,
    unfinished_table,
)
from pome_cli.runs.formatting import number

if TYPE_CHECKING:
    from pome_cli.experiments.report import Report


def _tasks(tasks: tuple[str, ...] | list[str]) -> str:
    return f"{len(tasks)} task{'s' if len(tasks) != 1 else ''} ({', '.join(tasks)})"


def _tasks_count(tasks: tuple[str, ...]) -> str:
    return f"{len(tasks)} task{'s' if len(tasks) != 1 else ''}"


def interval_section(intervals: Intervals | None) -> list[str]:
    """The lines of the "Interval estimates" section."""
    lines = ["", "## Interval estimates", ""]
    if intervals is None:
        lines.append(f"None: rliable is not installed ({RLIABLE_HINT}); the point "
                     "statistics above do not need it.")
        return lines
    if not intervals.per_task:
        lines.append("None: no finished run has finished a game.")
        return lines
    level = f"{CONFIDENCE:.0%}"
    lines += [
        f"{level} {CI_METHOD} bootstrap confidence intervals by rliable, {intervals.reps:,} "
        f"replications, seed {intervals.seed}. Per task: the mean final score over the "
        "cell's finished seeds (listed; no interval with one seed). Across tasks: a "
        "stratified bootstrap, resampling runs within each task (the tasks stay fixed).",
        "", "### Per task", "", per_task_table(intervals),
    ]
    per_task_refs = reference_line(intervals, (t.env for t in intervals.per_task))
    if per_task_refs:
        lines += ["", per_task_refs]
    lines += ["", "### Across tasks: normalised scores", ""]
    if not intervals.aggregates:
        lines.append("No aggregates: no task has a finished seed of every preset "
                     f"({', '.join(intervals.presets)}) and a normalised score.")
    else:
        lines += [
            "IQM (the mean of the middle 50 % of the runs × tasks scores) and mean of the "
            f"normalised final scores, over the {_tasks(intervals.tasks)} where every "
            f"preset ({', '.join(intervals.presets)}) has a finished seed. Each preset uses "
            "its first *k* finished seeds by seed number on every task, *k* its fewest "
            "finished seeds over these tasks (*seeds per task*; no interval with one).",
            "", aggregate_table(intervals), "", reference_line(intervals, intervals.tasks),
        ]
    if intervals.left_out_tasks:
        lines += ["", "Tasks left out of the aggregates:", ""]
        lines += [f"- {task}: {why}" for task, why in intervals.left_out_tasks.items()]
    left_seeds = left_out_seed_lines(intervals)
    if left_seeds:
        lines += ["", "Finished seeds left out of the aggregates:", "", *left_seeds]
    lines += ["", "Normalisation of each task (the raw scores mapped to 0 and 1; *fixed*: "
              "references shipped in `pome_cli/reference_scores/`, the same in every report, "
              "else taken from this report's runs):", "",
              *rule_lines(intervals), "", normalization_table(intervals)]
    lines += ["", "### Probability of improvement", ""]
    if not intervals.improvements:
        lines.append("No preset has a baseline with finished seeds on a common task.")
        return lines
    lines += [
        "P(X > Y): the probability that a run of X scores above a run of Y, its env's baseline "
        "or a preset named by `--compare X:Y`, on a task (ties count ½), averaged over the "
        "tasks where both have finished seeds; "
        "each uses its first *k* finished seeds by seed number, *k* its fewest over those "
        "tasks (*seeds per task*); the interval is from a stratified bootstrap resampling "
        "X's and Y's runs independently within each task (none with one seed each).",
        "", improvement_table(intervals),
    ]
    listed = improvement_task_lines(intervals)
    if listed:
        lines += ["", "The tasks of each P(X > Y):", "", *listed]
    return lines


def render_markdown(report: Report, dirs: list[Path], plots: list[Path], out: Path) -> str:
    """The text of ``report.md``."""
    finished = sum(r.status == "finished" for r in report.runs)
    names = ", ".join(shown_path(d) for d in dirs)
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
    lines += interval_section(report.intervals)
    bonus = bonus_size_table(report.cells)
    if bonus is not None:
        lines += ["", "## The bonus's size", "",
                  "Means over each run's iterations, then over its finished seeds: the mean "
                  "\\|bonus\\| over the mean \\|δ\\| of a rollout (at most α by the clip), the "
                  "share of samples where the clip binds (\\|ε − ε̄\\| > \\|δ\\|), and ε's "
                  "reward and value parts.", "", bonus]
    metric_files = {out / "plots" / m.filename for m in report.metrics}
    lines += metric_section(report, [p for p in plots if p in metric_files], out)
    lines += provenance_section(report.provenance)
    lines += ["", "## Runs not averaged in", "", unfinished_table(report.runs)]
    rest = [p for p in plots if p not in metric_files]
    if rest:
        lines += ["", "## Plots", ""]
        lines += [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in rest]
    return "\n".join(lines) + "\n"


def metric_section(report: Report, plots: list[Path], out: Path) -> list[str]:
    """The lines of the "Logged metrics" section (none without ``--metric``): how the curves
    are made, then each metric's plot, or why it has none."""
    if not report.metrics:
        return []
    lines = ["", "## Logged metrics", "",
             "Columns of the runs' `metrics.csv` against agent steps, one panel per task. A "
             "task's steps are cut into equal bins (at most "
             f"{METRIC_POINTS}); a seed's value in a bin is the mean of what it logged there; "
             "each line is the mean over a preset's finished seeds, its band a 95 % "
             "t-interval over those seeds, mean ± t(0.975, n − 1)·s/√n with s their std "
             "(ddof = 1), none where fewer than 2 seeds have a value."]
    drawn = {p.name: p for p in plots}
    for metric in report.metrics:
        lines += ["", f"### `{metric.metric}`", ""]
        path = drawn.get(metric.filename)
        if path is not None:
            lines.append(f"![{metric.metric}]({path.relative_to(out).as_posix()})")
        elif any(metric.curves.values()):
            lines.append("Not drawn: matplotlib is not installed.")
        else:
            lines.append("Not drawn: no finished run logged a value of it.")
    return lines


def summary_text(report: Report) -> str:
    """What ``pome report`` prints: the main table, win counts, aggregates, files."""
    lines = [markdown_table(report.cells, report.columns), ""]
    lines += [f"ours:  {w}" for w in report.wins]
    lines += [f"paper: {w}" for w in report.paper_wins]
    intervals = report.intervals
    if intervals is not None:
        for a in intervals.aggregates:
            k = a.selection.k
            lines.append(f"{a.metric} of normalised scores, {a.preset}: "
                         f"{number(a.estimate.point, NORMALIZED_DIGITS)} "
                         f"{interval(a.estimate, NORMALIZED_DIGITS)} over "
                         f"{_tasks_count(a.selection.tasks)}, {k} seed{'s' if k != 1 else ''} "
                         "per task")
        for i in intervals.improvements:
            lines.append(f"P({i.preset} > {i.baseline}) = "
                         f"{number(i.estimate.point, NORMALIZED_DIGITS)} "
                         f"{interval(i.estimate, NORMALIZED_DIGITS)} on "
                         f"{_tasks_count(i.x.tasks)}, {i.x.k} / {i.y.k} seeds per task")
    unfinished = sum(r.status != "finished" for r in report.runs)
    if unfinished:
        lines.append(f"{unfinished} runs not finished (not averaged in): see report.md")
    lines.append("wrote " + ", ".join(str(p) for p in report.files))
    return "\n".join(lines)
