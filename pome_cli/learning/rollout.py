"""The learner's buffers of one rollout: what the PPO update needs besides the wrapper's
advantages and returns."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

__all__ = ["RolloutBuffers"]


@dataclass
class RolloutBuffers:
    """Observations, actions, their log-probabilities and the policy's logits at each step,
    shaped ``(num_steps, num_envs, ...)`` and kept on the learner's device."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    logits: torch.Tensor

    @classmethod
    def zeros(
        cls,
        num_steps: int,
        num_envs: int,
        observation_space: gym.spaces.Box,
        num_actions: int,
        device: torch.device,
        *,
        obs_memory_format: torch.memory_format = torch.contiguous_format,
    ) -> RolloutBuffers:
        """Buffers for ``num_steps`` steps of ``num_envs`` envs, observations in their dtype.

        ``obs_memory_format=torch.channels_last`` (frames ``(C, H, W)``): the observations
        are stored channels-last, ``(num_steps, num_envs, H, W, C)`` in memory, viewed as
        ``(num_steps, num_envs, C, H, W)``. Every ``(N, C, H, W)`` slice or gather of them
        is then already in the layout of a channels-last convolution: its conversion to
        float is a plain cast, not a transposing copy.
        """
        obs_dtype = torch.from_numpy(np.zeros(0, observation_space.dtype)).dtype
        shape = (num_steps, num_envs)
        obs_shape = tuple(observation_space.shape)
        if obs_memory_format == torch.channels_last and len(obs_shape) == 3:
            c, h, w = obs_shape
            obs = torch.zeros((*shape, h, w, c), dtype=obs_dtype, device=device)
            obs = obs.permute(0, 1, 4, 2, 3)
        else:
            obs = torch.zeros((*shape, *obs_shape), dtype=obs_dtype, device=device)
        return cls(
            obs=obs,
            actions=torch.zeros(shape, dtype=torch.long, device=device),
            logprobs=torch.zeros(shape, device=device),
            logits=torch.zeros((*shape, num_actions), device=device),
        )
