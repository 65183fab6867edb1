"""``pome run``: start or resume a run, with progress, logging and clean interruption.

The run's process-wide settings are made here, through :mod:`pome_cli.runs.runtime`, for the
duration of the command: torch's thread count (``torch_threads``) before the trainer is built,
the SIGINT/SIGTERM handlers while it trains, and the thread hook that keeps a failed write on
TensorBoard's thread to the run's one line
(:func:`~pome_cli.runs.run_logger.writer_thread_errors`). A run directory that cannot be
written (a full disk) ends the run with one line, the trainer and logger closed.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Any, NamedTuple

from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint, remove_stale_temporaries
from pome_cli.runs.config import Config, diff_lines
from pome_cli.runs.errors import UserError
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.progress import TrainingProgress
from pome_cli.runs.provenance import record_segment
from pome_cli.runs.run_dir import (
    checkpoint_path,
    create_run_dir,
    default_run_dir,
    is_write_error,
    load_run_config,
    require_checkpoints_dir,
    require_run_dir,
    require_writable,
    write_failure,
    write_run_config,
)
from pome_cli.runs.run_logger import RunLogger, writer_thread_errors
from pome_cli.runs.runtime import StopFlag, resolve_device, torch_threads
from wrappers.process_fit import FitWorkerDied


def start_run(
    preset: str,
    overrides: list[str],
    options: dict[str, Any],
    *,
    run_dir: Path | None = None,
    dry_run: bool = False,
) -> int:
    """Resolves the config, then trains in a new run directory (or only builds, dry run)."""
    cfg = config_mod.resolve(preset, overrides, options)
    with torch_threads(cfg.torch_threads):
        return _start(cfg, preset, run_dir=run_dir, dry_run=dry_run)


def _start(cfg: Config, preset: str, *, run_dir: Path | None, dry_run: bool) -> int:
    trainer = PPOTrainer(cfg, device=resolve_device(cfg.device))
    if dry_run:
        try:
            print(config_mod.to_yaml(cfg), end="")
            print(config_mod.derived_line(cfg), end="")
            print(trainer.summary())
            for notice in trainer.notices:
                print(notice, file=sys.stderr)
            note = config_mod.rounding_note(cfg)
            if note is not None:
                print(note, file=sys.stderr)
        finally:
            trainer.close()
        return 0
    path = Path(run_dir) if run_dir is not None else default_run_dir(
        cfg, preset, trainer.spec.display
    )
    try:
        create_run_dir(path, cfg)
    except BaseException:
        trainer.close()
        raise
    note = config_mod.rounding_note(cfg)
    if note is not None:
        print(note, file=sys.stderr)
    return _train(trainer, path, run_name=path.name, resume_step=None)


RESUME_KEYS = ("device", "track")
"""The keys a resume may change (``--device``, ``--track``). ``config.yaml`` may give them
other values than the checkpoint's: what it says is the run's from then on (the file is
rewritten before the next checkpoint, so a run stopped in between leaves it so)."""


def resume_run(
    run_dir: Path, *, device: str | None = None, track: bool = False,
    restore_config: bool = False,
) -> int:
    """Continues the run in ``run_dir`` from its latest checkpoint, with its own config.

    Everything is checked before anything is written: ``config.yaml`` against the
    checkpoint's config, the device, that the run directory can be written and that the
    checkpoint fits its config. Any of them failing is a :class:`UserError` (one line) with
    the directory as it was.

    The checkpoint's config is the run's, but for :data:`RESUME_KEYS`; ``config.yaml`` must
    say the same. One that cannot be read or that differs is refused (naming the keys)
    unless ``restore_config``, which writes it again from the checkpoint. ``device`` and
    ``track`` change the run's config from here on, and ``config.yaml`` is rewritten
    (atomically) to say so. A run directory whose ``checkpoints/`` is gone is refused: it has
    nothing to continue from.
    """
    path = require_run_dir(run_dir)
    config = RunLayout(path).config
    final = checkpoint_path(path, "final")
    latest = checkpoint_path(path, "latest")
    if final.exists():
        state = load_checkpoint(final)
        saved = config_mod.from_dict(state["config"])
        problem = config_file_problem(path, saved)[1]
        if problem is not None:
            if not restore_config:
                raise _config_refusal(path, problem)
            write_run_config(path, saved)
            print(f"{config} {problem.text}: restored from the checkpoint", file=sys.stderr)
        print(f"run {path} is already finished at step {state['global_step']:,} ({final})")
        return 0
    require_checkpoints_dir(path)
    state = load_checkpoint(latest) if latest.exists() else None
    notes: list[str] = []
    rewrite = False
    if state is not None:
        cfg = config_mod.from_dict(state["config"])
        on_file, problem = config_file_problem(path, cfg)
        if problem is not None:
            if not restore_config:
                raise _config_refusal(path, problem)
            notes.append(f"{config} {problem.text}: restored from the checkpoint")
            rewrite = True
        elif on_file is not None and restore_config:
            if any(getattr(on_file, k) != getattr(cfg, k) for k in RESUME_KEYS):
                notes.append(f"{config} restored from the checkpoint")
                rewrite = True
        elif on_file is not None:
            notes += _take_resume_keys(cfg, on_file, config)
    else:
        cfg = load_run_config(path)
    changed = []
    if device is not None and device != cfg.device:
        changed.append(f"device: {cfg.device} → {device}")
        cfg.device = device
    if track and not cfg.track:
        changed.append("track: false → true")
        cfg.track = True
    if changed:
        notes.append(f"{config} updated: {'; '.join(changed)}")
        rewrite = True
    resolve_device(cfg.device)
    require_writable(path)
    with torch_threads(cfg.torch_threads):
        return _resume(cfg, path, latest, state, rewrite_config=rewrite, notes=notes)


class ConfigProblem(NamedTuple):
    """What is wrong with a run directory's ``config.yaml``."""

    text: str
    """``differs from its checkpoint's config in a, b`` or ``cannot be read (why)``."""
    differing: list[str]
    """The keys that differ (none when the file cannot be read)."""


def config_file_problem(path: Path, saved: Config) -> tuple[Config | None, ConfigProblem | None]:
    """The run directory ``path``'s ``config.yaml`` (``None`` if it cannot be read), and what
    is wrong with it against ``saved``, the config of its checkpoint: ``None`` when it says
    the same but for :data:`RESUME_KEYS`."""
    config = RunLayout(path).config
    try:
        on_file = load_run_config(path)
    except UserError as exc:
        reason = str(exc).splitlines()[0].removeprefix(f"cannot read {config}: ")
        return None, ConfigProblem(f"cannot be read ({reason})", [])
    differing = [key for key in (line.split(":", 1)[0] for line in diff_lines(saved, on_file))
                 if key not in RESUME_KEYS]
    if not differing:
        return on_file, None
    return on_file, ConfigProblem(
        "differs from its checkpoint's config in " + _some(differing), differing
    )


def _config_refusal(path: Path, problem: ConfigProblem) -> UserError:
    config = RunLayout(path).config
    new_run = (
        f"; or train the edited file as a new run: pome run --config {config} "
        "--run-dir NEW_DIR" if problem.differing else ""
    )
    return UserError(
        f"{config} {problem.text}; resume the run as saved, with the file restored from the "
        f"checkpoint: pome run --resume {path} --restore-config{new_run}"
    )


def _take_resume_keys(cfg: Config, on_file: Config, config: Path) -> list[str]:
    """Sets :data:`RESUME_KEYS` of ``cfg`` (the checkpoint's) to ``on_file``'s (``config``'s)
    where they differ; one note saying so, or none."""
    taken = []
    for key in RESUME_KEYS:
        mine, theirs = getattr(on_file, key), getattr(cfg, key)
        if mine != theirs:
            taken.append(f"{key}: {_yaml_scalar(mine)} (the checkpoint's: {_yaml_scalar(theirs)})")
            setattr(cfg, key, mine)
    if not taken:
        return []
    return [f"{config} says {'; '.join(taken)}: resuming with what {config.name} says"]


def _yaml_scalar(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def _some(keys: list[str], shown: int = 5) -> str:
    """``a, b, c`` (the first ``shown``, then ``and N more``)."""
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def _resume(
    cfg: Config, path: Path, latest: Path, state: dict[str, Any] | None, *,
    rewrite_config: bool, notes: list[str],
) -> int:
    """Builds the trainer and loads the checkpoint into it (the last checks), then writes:
    ``config.yaml`` if ``rewrite_config``, then what :func:`_train` writes."""
    trainer = PPOTrainer(cfg, device=resolve_device(cfg.device))
    try:
        if state is not None:
            try:
                trainer.load_state_dict(state)
            except (RuntimeError, KeyError, ValueError) as exc:
                first = str(exc).splitlines()[0]
                raise UserError(f"checkpoint {latest} does not fit its config: {first}") from None
        remove_stale_temporaries(latest.parent)  # left by a writer that was killed mid-write
        if rewrite_config:
            write_run_config(path, cfg)
    except BaseException:
        trainer.close()
        raise
    for note in notes:
        print(note, file=sys.stderr)
    if state is None:
        print(f"no checkpoint in {path} yet: starting it from the beginning", file=sys.stderr)
        return _train(trainer, path, run_name=path.name, resume_step=0)
    print(
        f"resuming {path} at iteration {trainer.iteration}, step {trainer.global_step:,}: "
        f"{resume_scope(trainer)}",
        file=sys.stderr,
    )
    return _train(trainer, path, run_name=path.name, resume_step=trainer.global_step)


def resume_scope(trainer: PPOTrainer) -> str:
    """What a resume restores, and whether the games in progress continue (one clause)."""
    restored = "agent, dynamics model, optimizers, schedules and RNGs restored"
    if trainer.envs.env_state is not None:
        return f"{restored}; the games in progress continue"
    return (
        f"{restored}; the games in progress are lost ({trainer.spec.family} envs give no "
        f"state to save): each of the {trainer.cfg.env.num_envs} envs starts a new game"
    )


STOP_NOTICE = (
    "stopping: the run ends after its current iteration (at once if it is collecting a "
    "rollout) and saves checkpoints/latest.pt; press Ctrl-C again to stop at once, without "
    "saving (it then resumes from its last checkpoint)"
)
"""What ``pome run`` prints at once on the first SIGINT or SIGTERM."""


def _train(trainer: PPOTrainer, path: Path, *, run_name: str, resume_step: int | None) -> int:
    with writer_thread_errors() as thread_errors:
        return _train_reporting(trainer, path, run_name=run_name, resume_step=resume_step,
                                thread_errors=thread_errors)


def _train_reporting(
    trainer: PPOTrainer, path: Path, *, run_name: str, resume_step: int | None,
    thread_errors: list[OSError],
) -> int:
    """:func:`_train`'s body: a run directory that cannot be written (a full disk) ends it
    with one line (:func:`~pome_cli.runs.run_dir.write_failure`), the trainer and the logger
    closed; ``thread_errors``: the writes that failed on TensorBoard's thread."""
    cfg = trainer.cfg
    try:
        record_segment(path, resume_step or 0, trainer.device)  # provenance.json
        logger = RunLogger(
            path,
            config=config_mod.to_dict(cfg),
            run_name=run_name,
            track=cfg.track,
            resume_step=resume_step,
            success_column=trainer.spec.family == "minigrid",
        )
    except BaseException as exc:
        trainer.close()
        if isinstance(exc, OSError) and is_write_error(path, exc):
            raise write_failure(path, exc, step=trainer.global_step) from None
        raise
    stop = StopFlag(notice=STOP_NOTICE, second_sigint_stops_now=True).install()
    total = cfg.planned_timesteps
    error: BaseException | None = None
    try:
        print(trainer.summary(), file=sys.stderr)
        for notice in trainer.notices:
            print(notice, file=sys.stderr)
        with TrainingProgress(total, trainer.global_step, title=trainer.spec.display) as bar:
            result = trainer.train(path, logger, stop=stop, on_iteration=bar.update,
                                   recent_scores=logger.recent_scores())
    except BaseException as exc:  # reported below, once the writers are closed
        error = exc
    finally:
        stop.uninstall()
        closing = _close(logger, trainer)
    if isinstance(error, KeyboardInterrupt):
        print(
            f"stopped at once by a second SIGINT: nothing saved since the last checkpoint; "
            f"continue from it with: pome run --resume {path}",
            file=sys.stderr,
        )
        return 128 + int(signal.SIGINT)
    if isinstance(error, FitWorkerDied):
        print(f"error: {error}, and the dynamics model's fit with it; continue from the last "
              f"checkpoint with: pome run --resume {path}", file=sys.stderr)
        return 1
    if error is not None and not (isinstance(error, OSError) and is_write_error(path, error)):
        raise error
    failed = error or closing or next(iter(thread_errors), None)
    if isinstance(failed, OSError):
        raise write_failure(path, failed, step=trainer.global_step) from None
    if result.status == "interrupted":
        name = signal.Signals(stop.signum).name if stop.signum else "signal"
        print(
            f"interrupted by {name} at step {result.global_step:,}: checkpoint "
            f"{result.checkpoint}; continue with: pome run --resume {path}",
            file=sys.stderr,
        )
        return 128 + int(stop.signum or signal.SIGINT)
    print(f"finished {result.global_step:,} steps: {result.checkpoint}", file=sys.stderr)
    return 0


def _close(logger: RunLogger, trainer: PPOTrainer) -> OSError | None:
    """Closes the run's logger, then its trainer, whatever happens; returns the logger's
    failure to write what it still held (a full disk), if any."""
    try:
        logger.close()
    except OSError as exc:
        return exc
    finally:
        trainer.close()
    return None
