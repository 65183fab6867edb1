"""What a sweep amounts to before it runs: the summary line that every invocation prints
(runs, agent steps, what is finished, to resume and to start) and ``--dry-run``'s table and
time estimate.
"""

from __future__ import annotations

import os
import statistics

from pome_cli.experiments.sweep.options import SweepOptions
from pome_cli.experiments.sweep.plan import RunSpec
from pome_cli.experiments.sweep.state import SweepRecord
from pome_cli.runs.formatting import duration, integer
from pome_cli.runs.layout import RunLayout


def count(n: float, noun: str) -> str:
    """``count(1, "env")`` → ``"1 env"``, ``count(2, "env")`` → ``"2 envs"``."""
    return f"{n:g} {noun}" + ("" if n == 1 else "s")


def steps_left(record: SweepRecord) -> int:
    """Agent steps that the runs not finished have still to take."""
    return sum(max(0, r["total_steps"] - r["steps"]) for r in record.runs.values()
               if r["state"] != "finished")


def steps_done(record: SweepRecord) -> int:
    """Agent steps that the sweep's runs have taken (a finished run's total; the others' as
    last read from their ``metrics.csv``)."""
    return sum(r["total_steps"] if r["state"] == "finished" else min(r["steps"], r["total_steps"])
               for r in record.runs.values())


def finished_count(record: SweepRecord) -> str:
    """``"3 finished"``, or ``"3 finished (1 with warnings)"`` when some have a warning."""
    n, warned = record.counts()["finished"], len(record.warnings())
    return f"{n} finished" + (f" ({warned} with warnings)" if warned else "")


def summary_line(record: SweepRecord, specs: list[RunSpec]) -> str:
    """Two lines: the plan's size, and what is finished, to resume and to start."""
    plan = record.plan
    total = sum(spec.total_steps for spec in specs)
    c = record.counts()
    resume = sum(1 for r in record.runs.values()
                 if r["state"] != "finished" and RunLayout(record.out / r["dir"]).is_run_dir())
    start = len(specs) - c["finished"] - resume
    rerun = f" ({c['failed']} of them failed before: rerun)" if c["failed"] else ""
    return (
        f"sweep {record.out}: {len(specs)} runs = {count(len(plan.presets), 'preset')} × "
        f"{count(len(plan.envs), 'env')} × {count(len(plan.seeds), 'seed')}, "
        f"{integer(total)} agent steps\n"
        f"  {finished_count(record)}, {resume} to resume, {start} to start{rerun}; "
        f"{integer(steps_left(record))} steps left"
    )


def measured_sps(record: SweepRecord) -> list[float]:
    """Per-run SPS of the finished and interrupted runs recorded in ``sweep.json``."""
    return [float(r["sps"]) for r in record.runs.values()
            if r.get("sps") and r["state"] in ("finished", "interrupted")]


def dry_run(record: SweepRecord, specs: list[RunSpec], opts: SweepOptions) -> str:
    """The text of ``pome sweep --dry-run``: the plan, what is left, and a time estimate."""
    lines = [summary_line(record, specs), "", f"  {'preset':<22}{'runs':>6}{'steps/run':>14}"
             f"{'steps':>18}"]
    for preset in record.plan.presets:
        mine = [s for s in specs if s.preset == preset]
        per_run = sorted({s.total_steps for s in mine})
        per = integer(per_run[0]) if len(per_run) == 1 else "varies"
        lines.append(f"  {preset:<22}{len(mine):>6}{per:>14}"
                     f"{integer(sum(s.total_steps for s in mine)):>18}")
    lines += ["", _time_estimate(record, opts), "  dry run: nothing was started or written"]
    return "\n".join(lines)


def _time_estimate(record: SweepRecord, opts: SweepOptions) -> str:
    measured = measured_sps(record)
    if opts.sps is not None:
        per_run_sps, source = opts.sps, "given by --sps"
    elif measured:
        per_run_sps = statistics.median(measured)
        source = f"median measured over {len(measured)} runs of this sweep"
    else:
        return "  time: unknown (give --sps, or run part of the sweep first)"
    if opts.max_concurrent is not None:
        slots, slots_note = opts.max_concurrent, "--max-concurrent"
    elif opts.address is None:
        cpus = os.cpu_count() or 1
        slots = max(1, int(cpus // opts.cpus_per_run))
        slots_note = f"{cpus} local CPUs / {opts.cpus_per_run:g} per run"
    else:
        slots, slots_note = 1, "cluster size unknown in a dry run; give --max-concurrent"
    left = steps_left(record)
    agg = per_run_sps * slots
    return (
        f"  time: {integer(left)} steps at {per_run_sps:,.0f} SPS per run ({source}) × "
        f"{slots} concurrent runs ({slots_note}) = {agg:,.0f} SPS: about "
        f"{duration(left / agg)}"
    )
