"""The Intrinsic Curiosity Module (Pathak et al. 2017).

An encoder ``φ`` maps observations to features; an inverse model predicts the action from
``(φ(s), φ(s'))``; a forward model predicts ``φ(s')`` from ``(φ(s), a)``. The curiosity bonus
is the forward model's error in feature space. The quantities, each a function:

======================================  =================================================
function                                quantity
======================================  =================================================
:func:`icm_bonus`                       ``r^int_t = η/2 ‖φ̂(s'_t) − φ(s'_t)‖²``
:func:`forward_loss`                    ``L_F = ½ mean_t ‖φ̂(s'_t) − φ(s'_t)‖²``
:func:`inverse_loss`                    ``L_I = mean_t −log p̂(a_t | φ(s_t), φ(s'_t))``
:func:`icm_loss`                        ``(1 − β) L_I + β L_F``, ``β = 0.2``
======================================  =================================================

As the paper's joint objective (its eq. 7) minimises ``L_F`` over the encoder too, the
gradient of ``L_F`` reaches ``φ`` through both ``φ(s)`` and ``φ(s')``, as in the authors'
code; the inverse loss keeps the features from collapsing.

How it differs from POME's target gap. Both compare a learned model with what the env did.
ICM's error is a distance between predicted and real *features* of the next state, in a space
trained to hold what the action controls, and it is a reward with a critic of its own. POME's
``ε_t = |r̂ + γV(T̂(s, a)) − (r + γV(s'))|`` is a distance between two *value targets*: the
next state counts only through ``V``, so a mispredicted next state that ``V`` does not tell
apart adds nothing, and it acts on the TD error of the task's own critic, centred on its
median and clipped to ``±|δ_t|``, so it can never outweigh the task's signal.
"""

from __future__ import annotations

import gymnasium as gym
import torch
import torch.nn.functional as F
from torch import nn

from wrappers.intrinsic.encoders import build_encoder, init_orthogonal

__all__ = ["ICMNetworks", "forward_loss", "icm_bonus", "icm_loss", "inverse_loss"]


class ICMNetworks(nn.Module):
    """``φ``, the inverse model and the forward model over one observation space and a
    ``Discrete`` action space. Features are the encoder's output, projected to
    ``feature_dim``; both models are ``Linear(256)–ReLU–Linear``."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 generator: torch.Generator, feature_dim: int = 64, hidden: int = 256) -> None:
        super().__init__()
        if not isinstance(action_space, gym.spaces.Discrete):
            raise ValueError(
                f"ICM's inverse model needs a Discrete action space, not {action_space}")
        self.num_actions = int(action_space.n)
        encoder = build_encoder(observation_space)
        self.encoder = nn.Sequential(encoder, nn.Linear(encoder.out_features, feature_dim))
        self.inverse = nn.Sequential(
            nn.Linear(2 * feature_dim, hidden), nn.ReLU(), nn.Linear(hidden, self.num_actions))
        self.forward_model = nn.Sequential(
            nn.Linear(feature_dim + self.num_actions, hidden), nn.ReLU(),
            nn.Linear(hidden, feature_dim))
        init_orthogonal(self, generator)

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(φ(s'), φ̂(s'), inverse logits)`` for a batch of transitions."""
        features = self.encoder(obs)
        next_features = self.encoder(next_obs)
        one_hot = F.one_hot(actions.long(), self.num_actions).to(features.dtype)
        predicted = self.forward_model(torch.cat([features, one_hot], dim=-1))
        logits = self.inverse(torch.cat([features, next_features], dim=-1))
        return next_features, predicted, logits


def icm_bonus(predicted: torch.Tensor, next_features: torch.Tensor, eta: float) -> torch.Tensor:
    """``η/2 ‖φ̂(s') − φ(s')‖²`` per sample."""
    return 0.5 * eta * ((predicted - next_features) ** 2).sum(dim=-1)


def forward_loss(predicted: torch.Tensor, next_features: torch.Tensor) -> torch.Tensor:
    """``L_F = ½ mean ‖φ̂(s') − φ(s')‖²`` over the batch."""
    return 0.5 * ((predicted - next_features) ** 2).sum(dim=-1).mean()


def inverse_loss(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``L_I``: the cross-entropy of the taken action under the inverse model."""
    return F.cross_entropy(logits, actions.long())


def icm_loss(inverse: torch.Tensor, forward: torch.Tensor, beta: float = 0.2) -> torch.Tensor:
    """``(1 − β) L_I + β L_F``."""
    return (1.0 - beta) * inverse + beta * forward
