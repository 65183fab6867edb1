"""The policy's action distributions, on the flat parameter vectors the agent outputs.

An agent's ``forward`` returns the policy's parameters as one float32 tensor ``(B, P)``:

* :data:`CATEGORICAL` (``Discrete`` actions): ``P = A`` logits;
* :data:`DIAGONAL_GAUSSIAN` (1-d ``Box`` actions): ``P = 2D``, the means and the log standard
  deviations (``[μ, log σ]``); the log-probability and the entropy are summed over the ``D``
  action dimensions.

The rollout keeps those parameters per step, so the KL term of the loss compares the policy
of the rollout with the current one in closed form. Sampling takes an explicit generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["CATEGORICAL", "DIAGONAL_GAUSSIAN", "PolicyDistribution"]

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class PolicyDistribution:
    """One family of action distributions (:data:`CATEGORICAL` or :data:`DIAGONAL_GAUSSIAN`)."""

    name: str
    continuous: bool

    # ------------------------------------------------------------------ categorical
    def log_prob(self, params: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log π(a|s)``, ``(B,)``."""
        if not self.continuous:
            log_policy = torch.log_softmax(params, dim=-1)
            return log_policy.gather(1, actions.long()[:, None]).squeeze(1)
        mean, log_std = params.chunk(2, dim=-1)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std - 0.5 * _LOG_2PI).sum(-1)

    def entropy(self, params: torch.Tensor) -> torch.Tensor:
        """``H[π(·|s)]``, ``(B,)``."""
        if not self.continuous:
            log_policy = torch.log_softmax(params, dim=-1)
            return -(log_policy.exp() * log_policy).sum(-1)
        _, log_std = params.chunk(2, dim=-1)
        return (log_std + 0.5 * (1.0 + _LOG_2PI)).sum(-1)

    def kl(self, old_params: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """``KL[π_old(·|s) || π(·|s)]``, ``(B,)``, in closed form."""
        if not self.continuous:
            old, new = torch.log_softmax(old_params, -1), torch.log_softmax(params, -1)
            return (old.exp() * (old - new)).sum(-1)
        mean0, log_std0 = old_params.chunk(2, dim=-1)
        mean1, log_std1 = params.chunk(2, dim=-1)
        var_ratio = torch.exp(2.0 * (log_std0 - log_std1))
        squared = (mean0 - mean1).square() * torch.exp(-2.0 * log_std1)
        return (log_std1 - log_std0 + 0.5 * (var_ratio + squared - 1.0)).sum(-1)

    def sample(
        self, params: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(actions, log π(actions))`` drawn with ``generator`` on the parameters' device.

        Categorical by the Gumbel-max trick (``argmax(logits + G)``, ``G = −log(−log U)``);
        Gaussian as ``μ + σ·ε``, ``ε ~ N(0, 1)``. Gaussian actions are not clipped here: the
        learner stores them as drawn and clips what it sends to the env.
        """
        if not self.continuous:
            u = torch.rand(params.shape, generator=generator, device=params.device)
            u = u.clamp_(min=torch.finfo(u.dtype).tiny)
            actions = torch.argmax(params - torch.log(-torch.log(u)), dim=-1)
            return actions, self.log_prob(params, actions)
        mean, log_std = params.chunk(2, dim=-1)
        noise = torch.randn(mean.shape, generator=generator, device=params.device)
        actions = mean + torch.exp(log_std) * noise
        return actions, self.log_prob(params, actions)

    def mode(self, params: torch.Tensor) -> torch.Tensor:
        """The most likely action: the argmax of the logits, or the mean."""
        if not self.continuous:
            return params.argmax(dim=-1)
        return params.chunk(2, dim=-1)[0]


CATEGORICAL = PolicyDistribution("categorical", continuous=False)
DIAGONAL_GAUSSIAN = PolicyDistribution("diagonal_gaussian", continuous=True)
