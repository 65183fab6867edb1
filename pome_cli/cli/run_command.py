"""``pome run``: start or resume a run, with progress, logging and clean interruption.

The run's process-wide settings are made here, through :mod:`pome_cli.runs.runtime`, for the
duration of the command: torch's thread count (``torch_threads``) before the trainer is built,
the SIGINT/SIGTERM handlers while it trains.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Any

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
    load_run_config,
    require_run_dir,
    write_run_config,
)
from pome_cli.runs.run_logger import RunLogger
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


def resume_run(
    run_dir: Path, *, device: str | None = None, track: bool = False,
    restore_config: bool = False,
) -> int:
    """Continues the run in ``run_dir`` from its latest checkpoint, with its own config.

    The checkpoint's config is the run's; ``config.yaml`` must say the same. One that cannot
    be read or that differs is refused (:class:`UserError`, naming the keys) unless
    ``restore_config``, which writes it again from the checkpoint. ``device`` and ``track``
    change the run's config from here on, and ``config.yaml`` is rewritten to say so.
    """
    path = require_run_dir(run_dir)
    final = checkpoint_path(path, "final")
    latest = checkpoint_path(path, "latest")
    remove_stale_temporaries(latest.parent)  # left by a writer that was killed mid-write
    if final.exists():
        state = load_checkpoint(final)
        check_config_file(path, config_mod.from_dict(state["config"]), restore=restore_config)
        print(f"run {path} is already finished at step {state['global_step']:,} ({final})")
        return 0
    state = load_checkpoint(latest) if latest.exists() else None
    if state is not None:
        cfg = config_mod.from_dict(state["config"])
        check_config_file(path, cfg, restore=restore_config)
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
        write_run_config(path, cfg)
        print(f"{RunLayout(path).config} updated: {'; '.join(changed)}", file=sys.stderr)
    with torch_threads(cfg.torch_threads):
        return _resume(cfg, path, latest, state)


def check_config_file(path: Path, saved: Config, *, restore: bool) -> None:
    """Refuses (:class:`UserError`) a run directory whose ``config.yaml`` cannot be read or
    differs from ``saved``, the config of its checkpoint; with ``restore``, writes the file
    again from ``saved`` instead (atomically) and says so."""
    config = RunLayout(path).config
    try:
        differing = [line.split(":", 1)[0] for line in diff_lines(saved, load_run_config(path))]
        problem = None if not differing else "differs from its checkpoint's config in " + (
            _some(differing)
        )
    except UserError as exc:
        reason = str(exc).splitlines()[0].removeprefix(f"cannot read {config}: ")
        differing, problem = [], f"cannot be read ({reason})"
    if problem is None:
        return
    if restore:
        write_run_config(path, saved)
        print(f"{config} {problem}: restored from the checkpoint", file=sys.stderr)
        return
    new_run = (
        f"; or train the edited file as a new run: pome run --config {config} "
        "--run-dir NEW_DIR" if differing else ""
    )
    raise UserError(
        f"{config} {problem}; resume the run as saved, with the file restored from the "
        f"checkpoint: pome run --resume {path} --restore-config{new_run}"
    )


def _some(keys: list[str], shown: int = 5) -> str:
    """``a, b, c`` (the first ``shown``, then ``and N more``)."""
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def _resume(cfg: Config, path: Path, latest: Path, state: dict[str, Any] | None) -> int:
    trainer = PPOTrainer(cfg, device=resolve_device(cfg.device))
    if state is None:
        print(f"no checkpoint in {path} yet: starting it from the beginning", file=sys.stderr)
        return _train(trainer, path, run_name=path.name, resume_step=0)
    try:
        trainer.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError) as exc:
        trainer.close()
        first = str(exc).splitlines()[0]
        raise UserError(f"checkpoint {latest} does not fit its config: {first}") from None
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
    cfg = trainer.cfg
    try:
        record_segment(path, resume_step or 0, trainer.device)  # provenance.json
    except BaseException:
        trainer.close()
        raise
    logger = RunLogger(
        path,
        config=config_mod.to_dict(cfg),
        run_name=run_name,
        track=cfg.track,
        resume_step=resume_step,
    )
    stop = StopFlag(notice=STOP_NOTICE, second_sigint_stops_now=True).install()
    total = cfg.planned_timesteps
    try:
        print(trainer.summary(), file=sys.stderr)
        for notice in trainer.notices:
            print(notice, file=sys.stderr)
        with TrainingProgress(total, trainer.global_step, title=trainer.spec.display) as bar:
            result = trainer.train(path, logger, stop=stop, on_iteration=bar.update,
                                   recent_scores=logger.recent_scores())
    except KeyboardInterrupt:
        print(
            f"stopped at once by a second SIGINT: nothing saved since the last checkpoint; "
            f"continue from it with: pome run --resume {path}",
            file=sys.stderr,
        )
        return 128 + int(signal.SIGINT)
    except FitWorkerDied as exc:
        print(f"error: {exc}, and the dynamics model's fit with it; continue from the last "
              f"checkpoint with: pome run --resume {path}", file=sys.stderr)
        return 1
    finally:
        stop.uninstall()
        logger.close()
        trainer.close()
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
