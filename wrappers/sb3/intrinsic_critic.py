"""The intrinsic critic :class:`~wrappers.sb3.IntrinsicBonusCallback` trains beside SB3's policy.

SB3's actor-critic has one value head, which keeps learning the extrinsic return. A
reward-level bonus's non-episodic return gets this separate network, ``V_int``: the bonus's
encoder for the observation space (:func:`wrappers.intrinsic.encoders.build_encoder`) and one
``Linear`` to a value, fitted on each rollout's intrinsic returns with the unclipped loss
``½ mean (V_int(s_t) − R^int_t)²`` (:func:`wrappers.intrinsic.returns.intrinsic_value_loss`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import torch
from torch import nn

from wrappers.intrinsic.encoders import build_encoder, init_orthogonal
from wrappers.intrinsic.returns import intrinsic_value_loss
from wrappers.validation import check_int, check_optional_positive, check_positive

__all__ = ["IntrinsicCritic"]


class IntrinsicCritic(nn.Module):
    """``V_int``: observations ``(B, *obs_shape)`` → values ``(B,)``, with its own Adam
    (``eps = 1e-5``) and shuffling generator.

    Args:
        observation_space: a 1-d ``Box`` or a small channels-last grid.
        generator: draws the initial weights (orthogonal, the value layer's gain 1).
        shuffle: shuffles the fit's minibatches.
        lr: the learning rate.
        epochs: passes over each rollout in :meth:`fit` (0: no update).
        minibatches: minibatches per pass.
        max_grad_norm: clip the gradient norm to this, or ``None``.
    """

    def __init__(self, observation_space: gym.Space, generator: torch.Generator,
                 shuffle: torch.Generator, *, lr: float = 1e-3, epochs: int = 4,
                 minibatches: int = 4, max_grad_norm: float | None = 0.5) -> None:
        super().__init__()
        encoder = build_encoder(observation_space)
        self.net = nn.Sequential(encoder, nn.Linear(encoder.out_features, 1))
        init_orthogonal(self.net, generator)
        nn.init.orthogonal_(self.net[-1].weight, 1.0, generator=generator)
        self.shuffle = shuffle
        self.epochs = check_int("critic_epochs", epochs, minimum=0)
        self.minibatches = check_int("critic_minibatches", minibatches)
        self.max_grad_norm = check_optional_positive("critic_max_grad_norm", max_grad_norm)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=check_positive("critic_lr", lr),
                                          eps=1e-5)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.float()).reshape(-1)

    def loss(self, obs: torch.Tensor, returns: torch.Tensor) -> float:
        """``½ mean (V_int(s) − R^int)²`` on ``obs`` ``(B, ...)`` and ``returns`` ``(B,)``,
        without training."""
        with torch.no_grad():
            return float(intrinsic_value_loss(self(obs), returns.float()))

    def fit(self, obs: torch.Tensor, returns: torch.Tensor) -> float:
        """Trains on ``(obs, returns)``; returns the mean minibatch loss (NaN: no step)."""
        count = obs.shape[0]
        size = max(1, count // self.minibatches)
        total, steps = 0.0, 0
        with torch.enable_grad(), torch.inference_mode(False):
            obs, returns = obs.clone(), returns.float().clone()
            for _ in range(self.epochs if count > 0 else 0):
                order = torch.randperm(count, generator=self.shuffle).to(obs.device)
                for start in range(0, size * self.minibatches, size):
                    index = order[start:start + size]
                    loss = intrinsic_value_loss(self(obs[index]), returns[index])
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if self.max_grad_norm is not None:
                        nn.utils.clip_grad_norm_(self.parameters(), self.max_grad_norm)
                    self.optimizer.step()
                    total += float(loss.detach())
                    steps += 1
        return total / steps if steps else float("nan")

    def training_state(self) -> dict[str, Any]:
        """The weights, the optimizer and the shuffling generator."""
        return {"network": self.state_dict(), "optimizer": self.optimizer.state_dict(),
                "shuffle": self.shuffle.get_state()}

    def load_training_state(self, state: Mapping[str, Any]) -> None:
        self.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.shuffle.set_state(state["shuffle"])
