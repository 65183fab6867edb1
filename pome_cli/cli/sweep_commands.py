"""The ``pome sweep`` and ``pome report`` commands, registered on the main Typer app."""

from __future__ import annotations

from pathlib import Path

import typer

# The default only: importing options loads neither Ray nor the rest of the sweep.
from pome_cli.experiments.sweep.options import DEFAULT_MAX_RETRIES


def register(app: typer.Typer) -> None:
    """Adds ``sweep`` and ``report`` to ``app``."""
    app.command(context_settings={"allow_interspersed_args": True})(sweep)
    app.command()(report)


def sweep(
    overrides: list[str] = typer.Argument(
        None, metavar="[KEY=VALUE]...", help="Config overrides for every run."
    ),
    presets: str = typer.Option(
        ..., "--presets",
        help="Comma-separated presets and config files (.yaml; a file is named by its stem).",
    ),
    envs: str = typer.Option(
        ..., "--envs", help="Comma-separated envs; 'paper49' = the paper's 49 Atari games."
    ),
    seeds: str = typer.Option("1,2,3", "--seeds", help="Comma-separated seeds."),
    out: Path = typer.Option(..., "--out", help="The sweep directory."),
    total_timesteps: int | None = typer.Option(
        None, "--total-timesteps", help="Agent steps per run (default: each preset's)."
    ),
    address: str | None = typer.Option(
        None, "--address",
        help="Ray cluster: 'auto', HOST:PORT or ray://HOST:PORT (default: a local Ray).",
    ),
    cpus_per_run: float = typer.Option(1.0, "--cpus-per-run", help="CPUs of each run."),
    gpus_per_run: float = typer.Option(0.0, "--gpus-per-run", help="GPUs of each run."),
    max_concurrent: int | None = typer.Option(
        None, "--max-concurrent", help="Runs in flight at most (default: what fits)."
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print the plan and a time estimate; start nothing."
    ),
    sps: float | None = typer.Option(
        None, "--sps", help="Per-run SPS for the dry run's estimate (default: measured)."
    ),
    max_retries: int = typer.Option(
        DEFAULT_MAX_RETRIES, "--max-retries",
        help="Retries of a run whose process dies (signal, OOM, lost Ray node), each "
        "resuming from its latest.pt; 0: none.",
    ),
) -> None:
    """Run presets × envs × seeds as Ray tasks; rerun the same command to resume."""
    from pome_cli.experiments.sweep.driver import run_sweep
    from pome_cli.experiments.sweep.options import SweepOptions
    from pome_cli.experiments.sweep.plan import parse_seeds, split_list

    opts = SweepOptions(
        out=out, address=address, cpus_per_run=cpus_per_run, gpus_per_run=gpus_per_run,
        max_concurrent=max_concurrent, sps=sps, max_retries=max_retries,
    )
    code = run_sweep(
        split_list(presets, "--presets"),
        split_list(envs, "--envs"),
        parse_seeds(seeds),
        total_timesteps,
        list(overrides or []),
        opts,
        dry=dry_run,
    )
    raise typer.Exit(code)


def report(
    sweep_dirs: list[Path] = typer.Argument(
        ..., metavar="DIR...",
        help="Directories made by pome sweep, or committed result folders of their run "
             "directories; several are combined into one report.",
    ),
    paper: str = typer.Option(
        "auto", "--paper",
        help="The paper's columns: table1, table2, none, or auto (those matching the presets).",
    ),
    out: Path | None = typer.Option(
        None, "--out",
        help="Where report.md, report.csv, aggregates.csv and plots/ go (default: DIR; needed "
             "for several).",
    ),
    metric: list[str] = typer.Option(
        None, "--metric", metavar="NAME",
        help="Also plot this column of the runs' metrics.csv (e.g. losses/entropy) over agent "
             "steps, per task and preset; repeatable.",
    ),
    compare: list[str] = typer.Option(
        None, "--compare", metavar="X:Y",
        help="Also P(X > Y) of preset X over preset Y (besides each preset's over its env's "
             "PPO), on the tasks both have; repeatable.",
    ),
    presets: str | None = typer.Option(
        None, "--presets", metavar="A,B,...",
        help="Only these presets' runs (comma-separated; default: every preset in DIR), so "
             "that the aggregates span the tasks these presets share.",
    ),
    envs: str | None = typer.Option(
        None, "--envs", metavar="ENV,...",
        help="Only the runs on these envs (comma-separated env ids; default: every env in "
             "DIR).",
    ),
) -> None:
    """Final scores over seeds with bootstrap intervals (rliable), next to the paper's tables;
    win counts; IQM and P(improvement) across tasks; plots."""
    from pome_cli.experiments.report import write_report
    from pome_cli.experiments.sweep.plan import split_list

    result = write_report(
        sweep_dirs, paper=paper, out=out, metrics=metric or [], compare=compare or [],
        presets=split_list(presets, "--presets") if presets is not None else [],
        envs=split_list(envs, "--envs") if envs is not None else [],
    )
    typer.echo(result.text)

