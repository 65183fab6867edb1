"""The ``pome`` command line (Typer).

Bad input never shows a traceback: :class:`~pome_cli.runs.errors.UserError` and usage errors are
printed as one line on stderr with exit code 2.
"""

from __future__ import annotations

import inspect
import json
import signal
import sys
from pathlib import Path
from typing import Any

import typer

from pome_cli import __version__
from pome_cli.runs import config as config_mod
from pome_cli.runs.errors import UserError

HELP_WIDTH = 100
"""The widest ``--help`` gets (click's default is 80), on a terminal at least this wide."""

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    context_settings={"max_content_width": HELP_WIDTH},
    help="POME: PPO with model-based explorations (Pan et al., AAAI 2019).",
)
presets_app = typer.Typer(
    add_completion=False,
    invoke_without_command=True,
    help="List the presets, or show one resolved.",
)
app.add_typer(presets_app, name="presets")
config_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Work with configs: presets, config files (*.yaml) and run directories.",
)
app.add_typer(config_app, name="config")


@app.command()
def version() -> None:
    """Print the version."""
    typer.echo(__version__)


@app.command(context_settings={"allow_interspersed_args": True})
def run(
    overrides: list[str] = typer.Argument(
        None, metavar="[KEY=VALUE]...", help="Config overrides, e.g. ppo.num_steps=64."
    ),
    preset: str = typer.Option(
        config_mod.DEFAULT_PRESET, "--preset",
        help="Preset name (see 'pome presets'), or a config file ending in .yaml.",
    ),
    config_file: Path | None = typer.Option(
        None, "--config",
        help="A config file of your own (.yaml): any subset of the schema, 'base:' optional.",
    ),
    env: str | None = typer.Option(None, "--env", help="Environment (see 'pome envs')."),
    run_dir: Path | None = typer.Option(None, "--run-dir", help="Where the run is written."),
    seed: int | None = typer.Option(None, "--seed", help="Seed (default: the preset's)."),
    total_timesteps: int | None = typer.Option(
        None, "--total-timesteps", help="Agent steps over all envs."
    ),
    device: str | None = typer.Option(None, "--device", help="auto, cpu, cuda or cuda:N."),
    track: bool = typer.Option(False, "--track", help="Log to Weights & Biases."),
    resume: Path | None = typer.Option(
        None, "--resume", help="Continue the run in this directory (its own config)."
    ),
    restore_config: bool = typer.Option(
        False, "--restore-config",
        help="With --resume: write the run's config.yaml again from its checkpoint.",
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Resolve, build, print the config and a summary; train nothing."
    ),
) -> None:
    """Train an agent: PPO, POME or model-based PPO, as the preset says."""
    from pome_cli.cli.run_command import resume_run, start_run

    options: dict[str, Any] = {}
    if env is not None:
        options["env.id"] = env
    if seed is not None:
        options["seed"] = seed
    if total_timesteps is not None:
        options["ppo.total_timesteps"] = total_timesteps
    if device is not None:
        options["device"] = device
    if track:
        options["track"] = True
    if resume is not None:
        extra = [name for name, given in (
            ("--env", env is not None), ("--seed", seed is not None),
            ("--total-timesteps", total_timesteps is not None),
            ("--run-dir", run_dir is not None), ("--dry-run", dry_run),
            ("KEY=VALUE overrides", bool(overrides)),
            ("--preset", preset != config_mod.DEFAULT_PRESET),
            ("--config", config_file is not None),
        ) if given]
        if extra:
            raise UserError(
                "--resume takes its config from the run directory; drop " + ", ".join(extra)
            )
        code = resume_run(resume, device=device, track=track, restore_config=restore_config)
    else:
        if restore_config:
            raise UserError("--restore-config goes with --resume DIR (it restores DIR's "
                            "config.yaml from its checkpoint)")
        source = _config_source(preset, config_file)
        code = start_run(source, list(overrides or []), options, run_dir=run_dir, dry_run=dry_run)
    raise typer.Exit(code)


def _config_source(preset: str, config_file: Path | None) -> str:
    """What ``pome run`` resolves: the ``--config`` file, else the ``--preset``."""
    if config_file is None:
        return preset
    if preset != config_mod.DEFAULT_PRESET:
        raise UserError("give --preset or --config, not both (a config file can say 'base:')")
    if not config_mod.is_config_file(str(config_file)):
        raise UserError(f"--config {config_file}: expected a file ending in .yaml")
    return str(config_file)


@app.command(name="eval")
def eval_command(
    checkpoint: Path = typer.Argument(..., help="A checkpoint written by 'pome run'."),
    episodes: int = typer.Option(10, "--episodes", help="Whole games to play."),
    seed: int | None = typer.Option(None, "--seed", help="Env and sampling seed."),
    deterministic: bool = typer.Option(
        False, "--deterministic/--stochastic", help="Greedy actions, or sample the policy."
    ),
    video: Path | None = typer.Option(
        None, "--video", help="Write one game (env 0's first) as .mp4/.gif; it says which."
    ),
    json_path: Path | None = typer.Option(None, "--json", help="Write the results as JSON."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
) -> None:
    """Play whole games with a checkpoint's policy; report raw game scores.

    A line per finished game goes to stderr as the games end; the table (and the video's line)
    to stdout.
    """
    from rich.console import Console
    from rich.table import Table

    from pome_cli.learning.evaluate import FinishedGame, evaluate_checkpoint
    from pome_cli.learning.video import write_video
    from pome_cli.runs.checkpoint import atomic_write_text
    from pome_cli.runs.formatting import duration, number
    from pome_cli.runs.runtime import resolve_device

    if video is not None and video.suffix.lower() not in (".mp4", ".gif"):
        raise UserError(f"--video must end in .mp4 or .gif, got {video.name}")
    frames: list | None = [] if video is not None else None

    def report_game(game: FinishedGame) -> None:
        elapsed = f"{game.elapsed:.1f} s" if game.elapsed < 60 else duration(game.elapsed)
        print(f"game {game.index + 1}/{game.episodes}: score {number(game.score, 1)}, "
              f"{game.length:,} steps ({elapsed})", file=sys.stderr, flush=True)

    result = evaluate_checkpoint(
        checkpoint,
        episodes=episodes,
        seed=seed,
        deterministic=deterministic,
        video_frames=frames,
        device=str(resolve_device(device)),
        on_game=report_game,
    )
    d = result.as_dict()
    table = Table(title=f"{result.env} @ {result.global_step:,} steps "
                        f"({'deterministic' if deterministic else 'stochastic'} policy)")
    for col in ("episodes", "mean ± std", "min", "max", "mean length"):
        table.add_column(col, justify="right")
    score = {k: number(d[k], 2, missing="nan") for k in ("mean", "std", "min", "max")}
    table.add_row(str(d["episodes"]), f"{score['mean']} ± {score['std']}", score["min"],
                  score["max"], f"{d['mean_length']:,.1f}")
    Console().print(table)
    payload: dict[str, Any] = {"checkpoint": str(checkpoint), **d}
    failed: UserError | None = None
    if video is not None and frames is not None:
        try:
            write_video(video, frames)
        except UserError as exc:
            failed = exc  # the scores are still written to --json
        else:
            shown = result.video_game  # env 0's first game: not always the first to finish
            payload["video"] = {
                "path": str(video),
                "game_index": shown,
                "score": None if shown is None else d["scores"][shown],
                "length": None if shown is None else d["lengths"][shown],
                "frames": len(frames),
            }
            where = "" if shown is None else (
                f"game {shown + 1} of {d['episodes']}, score {number(d['scores'][shown], 1)}, "
            )
            typer.echo(f"video: {video} ({where}{len(frames):,} frames)")
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(payload, indent=2))
    if failed is not None:
        raise failed


@presets_app.callback()
def presets_list(ctx: typer.Context) -> None:
    """List the presets with their descriptions."""
    if ctx.invoked_subcommand is not None:
        return
    for name in config_mod.preset_names():
        cfg = config_mod.resolve(name)
        typer.echo(f"{name:<20} {cfg.description}")


@presets_app.command("show")
def presets_show(
    name: str = typer.Argument(..., help="Preset name, or a config file ending in .yaml."),
    docs: bool = typer.Option(False, "--docs", help="Each key's doc as a comment."),
) -> None:
    """Print a preset (or config file) resolved over the schema."""
    cfg = config_mod.resolve(name)
    typer.echo(config_mod.to_yaml(cfg, docs=docs), nl=False)
    typer.echo(config_mod.derived_line(cfg), nl=False)


@config_app.command("diff")
def config_diff(
    a: str = typer.Argument(..., metavar="A", help="Preset, config file or run directory."),
    b: str = typer.Argument(..., metavar="B", help="Preset, config file or run directory."),
) -> None:
    """The settings that differ between A and B, one 'key: a → b' line each."""
    lines = config_mod.diff_lines(
        config_mod.resolve(config_mod.diff_source(a)),
        config_mod.resolve(config_mod.diff_source(b)),
    )
    typer.echo("\n".join(lines) if lines else f"{a} and {b} resolve to the same config")


@app.command()
def envs() -> None:
    """List the supported environments."""
    from pome_cli.envs.factory import (
        GYM_EXAMPLES,
        MINATAR_GAMES,
        MINIGRID_EXAMPLES,
        MINIGRID_INSTALL,
        paper_games,
    )

    games = paper_games()
    typer.echo(f"Atari, the paper's {len(games)} games (ale-py AtariVectorEnv; ROM ids work too):")
    for game in games:
        typer.echo(f"  {game}")
    typer.echo("MinAtar (pip install -e \".[minatar]\"):")
    for game in MINATAR_GAMES:
        typer.echo(f"  MinAtar/{game}-v1")
    typer.echo(f"MiniGrid, every MiniGrid-* id ({MINIGRID_INSTALL}), e.g.:")
    for name in MINIGRID_EXAMPLES:
        typer.echo(f"  {name}")
    typer.echo("Gymnasium, with Discrete actions and Box observations, e.g.:")
    for name in GYM_EXAMPLES:
        typer.echo(f"  {name}")


from pome_cli.cli.sweep_commands import register as _register_sweep  # noqa: E402

_register_sweep(app)


def _first_paragraph(text: str | None) -> str:
    """The first paragraph of a help text, on one line."""
    paragraphs = inspect.cleandoc(text or "").split("\n\n")
    return " ".join(paragraphs[0].split())


def _complete_short_helps(typer_app: typer.Typer) -> None:
    """Gives every command and group of ``typer_app`` (and of its groups) the whole first
    paragraph of its help as its short help, the line a ``--help`` lists it with: click
    otherwise cuts that line to the width left beside the names, ending it with '...'."""
    for command in typer_app.registered_commands:
        if not isinstance(command.short_help, str):
            text = command.help if isinstance(command.help, str) else None
            command.short_help = _first_paragraph(text or inspect.getdoc(command.callback))
    for group in typer_app.registered_groups:
        sub = group.typer_instance
        if sub is None:
            continue
        if not isinstance(sub.info.short_help, str):
            text = sub.info.help if isinstance(sub.info.help, str) else None
            sub.info.short_help = _first_paragraph(text or inspect.getdoc(sub.info.callback))
        _complete_short_helps(sub)


_complete_short_helps(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``pome`` console script."""
    args = sys.argv[1:] if argv is None else argv
    try:
        code = app(args=args, prog_name="pome", standalone_mode=False)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        sys.exit(128 + signal.SIGINT)
    except Exception as exc:
        # Typer's usage errors (bad option values, missing arguments, unknown options).
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        if type(exc).__name__ == "NoArgsIsHelpError":
            print(exc.format_message(), file=sys.stderr)
            sys.exit(0)
        message = " ".join(exc.format_message().split())
        print(f"error: {message}", file=sys.stderr)
        sys.exit(exc.exit_code or 2)
    sys.exit(code if isinstance(code, int) else 0)
