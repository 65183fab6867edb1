"""Random Network Distillation (Burda et al. 2018), as CleanRL's ``ppo_rnd_envpool.py`` has it.

A fixed, randomly initialised target network ``f`` and a trained predictor ``f̂`` both read
the next observation ``s'``, normalised by a running mean and std per feature and clipped to
±5 (:class:`wrappers.intrinsic.running_stats.RunningMeanStd`, started from random-agent
steps). The quantities, each a function:

======================================  =================================================
function                                quantity
======================================  =================================================
:func:`rnd_input`                       ``x = clip((s' − μ_obs) / σ_obs, −5, 5)``
:func:`rnd_bonus`                       ``r^int = ½ ‖f̂(x) − f(x)‖²`` (sum over features)
:func:`update_mask`                     which samples train the predictor: each with
                                        probability ``update_proportion``
:func:`rnd_predictor_loss`              ``L_RND = mean over the masked samples of
                                        mean_k (f̂_k(x) − f_k(x))²``
======================================  =================================================

The bonus is then divided by the running std of its per-env discounted sum
(:func:`wrappers.intrinsic.running_stats.normalize_intrinsic_rewards`) and gets its own
critic (:mod:`wrappers.intrinsic.returns`).
"""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import nn

from wrappers.intrinsic.encoders import build_encoder, init_orthogonal
from wrappers.intrinsic.running_stats import RunningMeanStd

__all__ = [
    "OBS_CLIP",
    "RNDNetworks",
    "rnd_bonus",
    "rnd_input",
    "rnd_predictor_loss",
    "update_mask",
]

OBS_CLIP = 5.0
"""The clip of the predictor's normalised input, CleanRL's ``.clip(-5, 5)``."""


class RNDNetworks(nn.Module):
    """The target ``f`` (frozen) and the predictor ``f̂`` over one observation space.

    As CleanRL's ``RNDModel``: the same encoder with LeakyReLU for both; the target ends in one
    ``Linear`` to ``feature_dim``, the predictor in three (ReLU between). The target's
    parameters never train (``requires_grad = False``).
    """

    def __init__(self, observation_space: gym.Space, generator: torch.Generator,
                 feature_dim: int = 512) -> None:
        super().__init__()
        target_encoder = build_encoder(observation_space, nn.LeakyReLU)
        predictor_encoder = build_encoder(observation_space, nn.LeakyReLU)
        width = target_encoder.out_features
        self.target = nn.Sequential(target_encoder, nn.Linear(width, feature_dim))
        self.predictor = nn.Sequential(
            predictor_encoder, nn.Linear(width, feature_dim), nn.ReLU(),
            nn.Linear(feature_dim, feature_dim), nn.ReLU(), nn.Linear(feature_dim, feature_dim))
        init_orthogonal(self, generator)
        for param in self.target.parameters():
            param.requires_grad = False

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f̂(x), f(x))`` for a normalised input ``x``."""
        return self.predictor(x), self.target(x)


def rnd_input(next_obs: torch.Tensor, obs_rms: RunningMeanStd) -> torch.Tensor:
    """``clip((s' − μ_obs) / σ_obs, −5, 5)`` in float32."""
    return obs_rms.normalize(next_obs.float(), clip=OBS_CLIP)


def rnd_bonus(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``½ ‖f̂(x) − f(x)‖²`` per sample: the raw intrinsic reward, before normalisation."""
    return 0.5 * ((target - predicted) ** 2).sum(dim=-1)


def update_mask(n: int, proportion: float, generator: torch.Generator,
                device: torch.device | str = "cpu") -> torch.Tensor:
    """A float mask of ``n`` samples, each 1 with probability ``proportion``."""
    draws = torch.rand(n, generator=generator, device=device)
    return (draws < proportion).float()


def rnd_predictor_loss(predicted: torch.Tensor, target: torch.Tensor,
                       mask: torch.Tensor) -> torch.Tensor:
    """The predictor's loss: the per-sample mean squared error over features, averaged over
    the samples the mask keeps (at least one in the denominator), the target detached."""
    per_sample = ((predicted - target.detach()) ** 2).mean(dim=-1)
    return (per_sample * mask).sum() / mask.sum().clamp_min(1.0)
