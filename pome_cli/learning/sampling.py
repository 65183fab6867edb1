"""Sampling actions from a categorical policy with an explicit generator."""

from __future__ import annotations

import torch

__all__ = ["sample_actions"]


def sample_actions(
    logits: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical sampling by the Gumbel-max trick: ``(actions, log π(actions))``.

    ``argmax(logits + G)`` with ``G = −log(−log U)``, ``U ~ Uniform(0, 1)`` drawn from
    ``generator`` on the logits' device, is a sample of ``softmax(logits)``.
    """
    u = torch.rand(logits.shape, generator=generator, device=logits.device)
    u = u.clamp_(min=torch.finfo(u.dtype).tiny)
    actions = torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)
    logprobs = torch.log_softmax(logits, dim=-1).gather(1, actions[:, None]).squeeze(1)
    return actions, logprobs
