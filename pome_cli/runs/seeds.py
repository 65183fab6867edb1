"""Every seed a run uses, derived from its one ``seed`` by :class:`SeedPlan`.

The offsets are part of what makes a run reproducible and a resumed run identical to an
uninterrupted one: changing one changes every result, so they are written down once, here.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SeedPlan"]

RESET_STRIDE = 7919
"""A prime: the env reset seed of a ``train`` call that starts after ``k`` iterations is
``seed + 7919·k``, so that a resumed run does not replay the games of its first iterations."""


@dataclass(frozen=True)
class SeedPlan:
    """The seeds of the run with seed ``seed``."""

    seed: int

    @property
    def agent_init_seed(self) -> int:
        """torch's CPU seed while the actor-critic's initial weights are drawn."""
        return self.seed

    @property
    def action_generator_seed(self) -> int:
        """The generator of the rollout's action sampling."""
        return self.seed

    @property
    def minibatch_generator_seed(self) -> int:
        """The generator of the PPO update's minibatch shuffles."""
        return self.seed + 1

    @property
    def wrapper_seed(self) -> int:
        """The POME wrapper's own generator (its dynamics model's minibatch shuffles)."""
        return self.seed + 2

    def env_reset_seed(self, iteration: int) -> int:
        """The envs' reset seed of a ``train`` call that starts after ``iteration`` completed
        iterations (``seed`` itself for a fresh run)."""
        return self.seed + RESET_STRIDE * iteration

    @property
    def eval_seed(self) -> int:
        """``pome eval``'s default seed (envs and action sampling), apart from training's."""
        return self.seed + 10_000
