"""The report's tables: markdown for ``report.md``, CSV for ``report.csv`` and
``aggregates.csv`` (numbers unrounded, empty where undefined)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable

import numpy as np

from pome_cli.experiments.report.intervals import CI_METHOD, Estimate, Intervals, Selection
from pome_cli.experiments.report.normalization import RULES
from pome_cli.experiments.report.reading import BONUS_SIZE_COLUMNS, LAST_GAMES, RunData
from pome_cli.experiments.report.reference import COLUMN_LABELS
from pome_cli.experiments.report.statistics import Cell, improvement, paper_improvement
from pome_cli.runs.formatting import MISSING, exact, number, percent

NORMALIZED_DIGITS = 3
"""Decimals of normalised scores and probabilities in report.md."""


def _table(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def _num(x: float | None) -> str:
    """A CSV number: exact, empty when undefined."""
    return exact(None if x is None else float(x), missing="")


def interval(estimate: Estimate | None, digits: int = 1) -> str:
    """``[lo, hi]`` of an estimate, ``—`` without an interval."""
    if estimate is None or not estimate.has_interval:
        return MISSING
    return f"[{number(estimate.lo, digits)}, {number(estimate.hi, digits)}]"


def _steps(cell: Cell) -> str:
    steps = sorted({r.steps for r in cell.finished})
    if not steps:
        return MISSING
    return f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}–{steps[-1]:,}"


def _games(cell: Cell) -> str:
    games = [r.final_games for r in cell.finished]
    if not games:
        return MISSING
    return str(LAST_GAMES) if min(games) == LAST_GAMES else f"{min(games)} (fewest)"


# ----------------------------------------------------------------- the point statistics
def markdown_table(cells: list[Cell], columns: dict[str, str]) -> str:
    """The main table of ``report.md``."""
    by_key = {(c.env, c.preset): c for c in cells}
    head = ["env", "preset", "seeds", "final score", "s.e.", "steps", "games", "vs baseline"]
    if columns:
        head += ["paper", "paper vs PPO"]
    rows = []
    for c in cells:
        seeds = str(len(c.finished))
        if c.gameless:
            seeds += f" ({c.gameless} without a finished game)"
        if c.others:
            seeds += f" (+{len(c.others)} not finished)"
        gain = improvement(c, by_key)
        vs = "baseline" if c.target == "model_free" and c.baseline is None else (
            f"{percent(gain)} vs {c.baseline}" if math.isfinite(gain) else MISSING)
        row = [c.env, c.preset, seeds, number(c.mean), number(c.se), _steps(c), _games(c), vs]
        if columns:
            label = (f"{number(c.paper)} ({COLUMN_LABELS[c.paper_column]})" if c.paper_column
                     else MISSING)
            row += [label, percent(paper_improvement(c))]
        rows.append(row)
    return _table(head, rows)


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
            means.append(f"{np.mean(seen):.4g}" if seen else MISSING)
        rows.append([c.env, c.preset, str(len(logged)), *means])
    if not rows:
        return None
    return _table(["env", "preset", "seeds", *BONUS_SIZE_COLUMNS.values()], rows)


def unfinished_table(runs: list[RunData]) -> str:
    """The runs not averaged in, with their steps."""
    rest = sorted((r for r in runs if r.status != "finished"), key=lambda r: r.key)
    if not rest:
        return "Every run is finished."
    rows = []
    for r in rest:
        total = f" of {r.total_steps:,}" if r.total_steps else ""
        rows.append([r.key, r.status, f"{r.steps:,}{total}", r.note.replace("|", "\\|")])
    return _table(["run", "status", "steps", "note"], rows)


# ------------------------------------------------------------------- the intervals
def _seed_list(seeds: list[int] | tuple[int, ...]) -> str:
    return ", ".join(map(str, seeds))


def per_task_table(intervals: Intervals) -> str:
    """Per (env, preset): the seeds, the mean final score, its CI and its normalised score."""
    rows = [[t.env, t.preset, _seed_list(t.seeds), number(t.mean.point), interval(t.mean),
             number(t.normalized, NORMALIZED_DIGITS)]
            for t in intervals.per_task]
    return _table(["env", "preset", "seeds", "mean final score", "95% CI", "normalised mean"],
                  rows)


def aggregate_table(intervals: Intervals) -> str:
    """Per preset: the IQM and the mean of its normalised scores across tasks, their CIs, and
    the tasks and seeds per task they are over."""
    rows = []
    for preset in intervals.presets:
        found = {a.metric: a for a in intervals.aggregates if a.preset == preset}
        if not found:
            continue
        iqm, mean = found["IQM"], found["mean"]
        rows.append([preset, number(iqm.estimate.point, NORMALIZED_DIGITS),
                     interval(iqm.estimate, NORMALIZED_DIGITS),
                     number(mean.estimate.point, NORMALIZED_DIGITS),
                     interval(mean.estimate, NORMALIZED_DIGITS),
                     str(len(iqm.selection.tasks)), str(iqm.selection.k)])
    return _table(["preset", "IQM", "95% CI", "mean", "95% CI", "tasks", "seeds per task"],
                  rows)


TASKS_IN_A_CELL = 8
"""A table cell names at most this many tasks (more are counted, and listed below it)."""


def task_cell(tasks: tuple[str, ...]) -> str:
    """The tasks of a row: named, or counted when there are more than :data:`TASKS_IN_A_CELL`."""
    return ", ".join(tasks) if len(tasks) <= TASKS_IN_A_CELL else f"{len(tasks)} tasks"


def improvement_table(intervals: Intervals) -> str:
    """P(X > Y) of each preset over its baseline, its CI, tasks and seeds per task."""
    rows = [[i.preset, i.baseline, number(i.estimate.point, NORMALIZED_DIGITS),
             interval(i.estimate, NORMALIZED_DIGITS), task_cell(i.x.tasks),
             f"{i.x.k} / {i.y.k}"]
            for i in intervals.improvements]
    return _table(["X", "Y", "P(X > Y)", "95% CI", "tasks", "seeds per task (X / Y)"],
                  rows)


def improvement_task_lines(intervals: Intervals) -> list[str]:
    """A bullet naming the tasks of each P(X > Y) whose row only counts them."""
    return [f"- {i.preset} over {i.baseline}: {', '.join(i.x.tasks)}"
            for i in intervals.improvements if len(i.x.tasks) > TASKS_IN_A_CELL]


def _reference(x: float) -> str:
    """A reference score as its table has it: 6 significant digits, thousands separated."""
    return f"{x:,.6g}" if math.isfinite(x) else MISSING


FROM_RUNS = "no: this report's runs"
"""The *fixed* cell of a task whose 0 or 1 comes from the report's own runs."""


def normalization_table(intervals: Intervals) -> str:
    """Each task's normalisation: its rule, the raw scores that map to 0 and 1, and whether
    they are fixed references or come from the report's runs."""
    rows = []
    for task, norm in intervals.normalizations.items():
        reference = norm.reference if norm.reference != task else ""
        note = "; ".join(filter(None, [reference, norm.note]))
        rows.append([task, norm.rule, _reference(norm.zero), _reference(norm.one),
                     "yes" if norm.fixed else FROM_RUNS, note.replace("|", "\\|") or MISSING])
    return _table(["task", "rule", "0 at", "1 at", "fixed", "note"], rows)


def rule_lines(intervals: Intervals) -> list[str]:
    """A bullet per rule in use, saying what it computes."""
    used = dict.fromkeys(n.rule for n in intervals.normalizations.values())
    return [f"- *{rule}*: {RULES[rule]}." for rule in used]


def reference_line(intervals: Intervals, tasks: Iterable[str]) -> str:
    """The sentence under a table of normalised scores over ``tasks``: the raw scores at 0
    and at 1 of each (or a pointer to the normalisation table when there are more than
    :data:`TASKS_IN_A_CELL`), and whether they are fixed; a task without fixed references is
    named in bold, its normalised scores changing with the runs in the report. Empty without
    tasks."""
    norms = [intervals.normalizations[t] for t in dict.fromkeys(tasks)
             if t in intervals.normalizations]
    if not norms:
        return ""
    if len(norms) <= TASKS_IN_A_CELL:
        listed = ", ".join(f"{n.task} {_reference(n.zero)} / {_reference(n.one)}"
                           + ("" if n.fixed else " (this report's runs)") for n in norms)
        text = f"Normalised by the raw scores at 0 / at 1: {listed}"
    else:
        text = (f"Normalised by the raw scores at 0 and at 1 of the {len(norms)} tasks in the "
                "normalisation table")
    loose = [n for n in norms if not n.fixed]
    if not loose:
        return text + "; fixed per-task references, the same in every report."
    rules = ", ".join(f"*{r}*" for r in dict.fromkeys(n.rule for n in loose))
    others = " The other tasks' references are fixed." if len(loose) < len(norms) else ""
    return (f"{text}. **No fixed reference for {', '.join(n.task for n in loose)}: min-max "
            f"over this report's runs ({rules}), so these normalised scores change with the "
            f"runs in the report.**{others}")


def left_out_seed_lines(intervals: Intervals) -> list[str]:
    """A bullet per preset whose aggregates left finished seeds out, naming them."""
    lines = []
    for preset in intervals.presets:
        chosen = intervals.selection(preset)
        if chosen is None or not chosen.left_out:
            continue
        parts = [f"{task} seed{'s' if len(seeds) > 1 else ''} {_seed_list(seeds)}"
                 for task, seeds in chosen.left_out.items()]
        lines.append(f"- {preset} (first {chosen.k} by seed number): left out "
                     + "; ".join(parts))
    return lines


# ------------------------------------------------------------------------------- CSV
def csv_text(cells: list[Cell], intervals: Intervals | None = None) -> str:
    """``report.csv``: one row per (env, preset), numbers unrounded, empty for undefined; with
    intervals, the mean's CI and its normalised score too."""
    by_key = {(c.env, c.preset): c for c in cells}
    per_task = {(t.env, t.preset): t for t in intervals.per_task} if intervals else {}
    norms = intervals.normalizations if intervals else {}
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([
        "env", "preset", "target", "baseline", "n_seeds", "n_not_finished", "mean", "se",
        "steps_min", "steps_max", "games_min", "seed_scores", "rel_improvement_pct",
        "paper_column", "paper", "paper_ppo", "paper_rel_improvement_pct",
        "mean_ci_lo", "mean_ci_hi", "ci_seeds", "normalization", "normalized_mean",
    ])
    for c in cells:
        steps = [r.steps for r in c.finished]
        task = per_task.get((c.env, c.preset))
        norm = norms.get(c.env)
        writer.writerow([
            c.env, c.preset, c.target or "", c.baseline or "", len(c.finished), len(c.others),
            _num(c.mean), _num(c.se), min(steps, default=""), max(steps, default=""),
            min((r.final_games for r in c.finished), default=""),
            ";".join(f"{r.seed}:{r.final_score!r}" for r in c.finished),
            _num(improvement(c, by_key)), c.paper_column or "", _num(c.paper),
            _num(c.paper_ppo), _num(paper_improvement(c)),
            _num(task.mean.lo) if task else "", _num(task.mean.hi) if task else "",
            len(task.seeds) if task else "", norm.rule if norm else "",
            _num(task.normalized) if task else "",
        ])
    return out.getvalue()


def _left_out(selection: Selection) -> str:
    return ";".join(f"{t}:{','.join(map(str, s))}" for t, s in selection.left_out.items())


def aggregates_csv_text(intervals: Intervals) -> str:
    """``aggregates.csv``: one row per aggregate (IQM and mean per preset, P(X > Y) per
    preset and baseline), with its CI, tasks, seeds per task and the seeds left out."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["preset", "metric", "versus", "point", "lo", "hi", "n_tasks", "tasks",
                     "seeds_per_task", "versus_seeds_per_task", "seeds_left_out",
                     "versus_seeds_left_out", "reps", "seed", "method"])
    common = [intervals.reps, intervals.seed, f"{CI_METHOD}, stratified bootstrap"]
    for a in intervals.aggregates:
        s = a.selection
        writer.writerow([a.preset, a.metric, "", _num(a.estimate.point), _num(a.estimate.lo),
                         _num(a.estimate.hi), len(s.tasks), ";".join(s.tasks), s.k, "",
                         _left_out(s), "", *common])
    for i in intervals.improvements:
        writer.writerow([i.preset, "P(X > Y)", i.baseline, _num(i.estimate.point),
                         _num(i.estimate.lo), _num(i.estimate.hi), len(i.x.tasks),
                         ";".join(i.x.tasks), i.x.k, i.y.k, _left_out(i.x), _left_out(i.y),
                         *common])
    return out.getvalue()
