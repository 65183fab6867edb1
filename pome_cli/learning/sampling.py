"""Sampling actions from a categorical policy with an explicit generator."""

from __future__ import annotations

import torch

from pome_cli.learning.distributions import CATEGORICAL

__all__ = ["sample_actions"]


def sample_actions(
    logits: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical sampling by the Gumbel-max trick: ``(actions, log π(actions))``.

    ``argmax(logits + G)`` with ``G = −log(−log U)``, ``U ~ Uniform(0, 1)`` drawn from
    ``generator`` on the logits' device, is a sample of ``softmax(logits)``.
    """
    return CATEGORICAL.sample(logits, generator)
