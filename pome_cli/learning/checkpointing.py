"""The learner's checkpoints: what they hold, and when :meth:`PPOTrainer.train
<pome_cli.learning.learner.PPOTrainer.train>` writes them.

A checkpoint (:func:`pome_cli.runs.checkpoint.save_checkpoint`) holds the state of an
iteration boundary: the config, the agent and its optimizer, the env stack's entries
(``wrapper``, ``env_state``, ``normalization``: :meth:`~pome_cli.envs.stack.EnvStack.state_dict`),
the counters, the action and minibatch generators, the env's name and the package version.
``checkpoints/latest.pt`` is written every ``checkpoint_every`` iterations and when a run
stops, ``checkpoints/final.pt`` after the last iteration.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pome_cli import __version__
from pome_cli.learning.ppo_update import load_optimizer_state
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import save_checkpoint
from pome_cli.runs.layout import RunLayout

if TYPE_CHECKING:
    from pome_cli.learning.learner import PPOTrainer

__all__ = [
    "TrainResult",
    "finish",
    "interrupt",
    "load_trainer_state",
    "rng_state",
    "save_on_cadence",
    "trainer_state",
]


@dataclass
class TrainResult:
    """How a call of :meth:`PPOTrainer.train <pome_cli.learning.learner.PPOTrainer.train>`
    ended."""

    status: str
    """'finished', 'interrupted', or 'paused' (stopped after max_iterations)."""
    global_step: int
    iteration: int
    checkpoint: Path | None


def rng_state(trainer: PPOTrainer) -> dict[str, Any]:
    """The states of the trainer's action and minibatch generators."""
    return {
        "action": trainer.action_generator.get_state(),
        "minibatch": trainer.minibatch_generator.get_state(),
    }


def trainer_state(trainer: PPOTrainer, rng: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything a checkpoint holds at an iteration boundary (``rng``: the generators'
    states to save, by default their current ones)."""
    envs = trainer.envs.state_dict()
    return {
        "config": config_mod.to_dict(trainer.cfg),
        "agent": trainer.agent.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "wrapper": envs["wrapper"],
        "global_step": trainer.global_step,
        "iteration": trainer.iteration,
        "rng": rng if rng is not None else rng_state(trainer),
        "env": trainer.spec.__dict__,
        "env_state": envs["env_state"],
        "normalization": envs["normalization"],
        "pome_version": __version__,
    }


def load_trainer_state(trainer: PPOTrainer, state: dict[str, Any]) -> None:
    """Restores a checkpoint's agent, optimizers, env stack, counters and generators."""
    trainer.agent.load_state_dict(state["agent"])
    load_optimizer_state(trainer.optimizer, state["optimizer"])
    trainer.envs.load_state_dict(state)
    trainer.global_step = int(state["global_step"])
    trainer.iteration = int(state["iteration"])
    rng = state.get("rng", {})
    if "action" in rng:
        trainer.action_generator.set_state(rng["action"])
    if "minibatch" in rng:
        trainer.minibatch_generator.set_state(rng["minibatch"])


def saves_now(trainer: PPOTrainer) -> bool:
    """Whether :func:`save_on_cadence` saves at the trainer's current iteration."""
    every, last = trainer.cfg.checkpoint_every, trainer.cfg.num_iterations
    return trainer.iteration % every == 0 and trainer.iteration < last


def save_on_cadence(trainer: PPOTrainer, layout: RunLayout) -> None:
    """``latest.pt`` every ``checkpoint_every`` iterations (the last one: :func:`finish`)."""
    if saves_now(trainer):
        save_checkpoint(layout.latest, trainer_state(trainer))


def finish(trainer: PPOTrainer, layout: RunLayout) -> TrainResult:
    """``final.pt`` (and ``latest.pt``) after the last iteration; else ``latest.pt``."""
    state = trainer_state(trainer)
    save_checkpoint(layout.latest, state)
    if trainer.iteration >= trainer.cfg.num_iterations:
        save_checkpoint(layout.final, state)
        return TrainResult("finished", trainer.global_step, trainer.iteration, layout.final)
    return TrainResult("paused", trainer.global_step, trainer.iteration, layout.latest)


def interrupt(trainer: PPOTrainer, layout: RunLayout, rng: dict[str, Any] | None) -> TrainResult:
    """Saves the state of the last completed iteration (a partial rollout is dropped;
    ``rng``: the generators' states at its start, ``None`` between iterations)."""
    save_checkpoint(layout.latest, trainer_state(trainer, rng))
    return TrainResult("interrupted", trainer.global_step, trainer.iteration, layout.latest)
