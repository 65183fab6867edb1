"""RND's observation statistics started from a random agent's steps, before training.

CleanRL's ``ppo_rnd_envpool.py`` steps its envs ``num_steps · num_iterations_obs_norm_init``
times with uniformly random actions and merges the observations into ``obs_rms`` one
rollout's worth (``num_steps · num_envs``) at a time, so that the predictor's normalised input
means something from the first rollout on. :func:`random_agent_obs_stats` does that on any
Gymnasium vector env, its actions drawn from a numpy ``Generator`` (no global random state).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv

from wrappers.intrinsic.running_stats import RunningMeanStd
from wrappers.validation import check_int

__all__ = ["random_actions", "random_agent_obs_stats"]


def random_actions(space: gym.Space, num_envs: int, rng: np.random.Generator) -> np.ndarray:
    """``num_envs`` uniformly random actions of one env's action ``space``, from ``rng``.

    ``Discrete``, ``MultiDiscrete``, ``MultiBinary`` and bounded ``Box`` spaces; a ``TypeError``
    for any other.
    """
    if isinstance(space, gym.spaces.Discrete):
        return rng.integers(space.start, space.start + space.n, size=num_envs).astype(space.dtype)
    if isinstance(space, gym.spaces.MultiDiscrete):
        low = np.broadcast_to(space.start, space.nvec.shape)
        return rng.integers(low, low + space.nvec, size=(num_envs, *space.nvec.shape)).astype(
            space.dtype)
    if isinstance(space, gym.spaces.MultiBinary):
        return rng.integers(0, 2, size=(num_envs, *space.shape)).astype(space.dtype)
    if isinstance(space, gym.spaces.Box) and space.is_bounded("both"):
        return rng.uniform(space.low, space.high, size=(num_envs, *space.shape)).astype(
            space.dtype)
    raise TypeError(f"no uniformly random action of the action space {space}")


def random_agent_obs_stats(
    envs: VectorEnv,
    num_steps: int,
    rng: np.random.Generator,
    *,
    obs_rms: RunningMeanStd | None = None,
    merge_every: int = 128,
) -> RunningMeanStd:
    """Steps ``envs`` ``num_steps`` times with random actions and merges what they observe.

    The envs are reset first (with a seed drawn from ``rng``), then every ``step()``'s returned
    observations are merged into ``obs_rms``, ``merge_every`` steps of all envs at a time (a
    rollout's worth, as CleanRL merges them; the last batch may be shorter). The envs are left
    as the last step left them: reset them before training.

    Pass the env beneath any recording wrapper (a
    :class:`~wrappers.PomeVectorWrapper` would record these steps as rollouts), and hand the
    result to :class:`~wrappers.intrinsic.RNDVectorWrapper` as its ``obs_rms``.

    Args:
        envs: a vector env with ``single_observation_space`` and ``single_action_space``.
        num_steps: ``step()`` calls (CleanRL: ``num_steps · num_iterations_obs_norm_init``,
            128 · 50); 0 merges nothing.
        rng: draws the reset's seed and the actions.
        obs_rms: the statistics to merge into; ``None``: fresh ones of the observation shape.
        merge_every: steps per merged batch.

    Returns:
        ``obs_rms`` (the one given, merged into, or the new one).

    Example:

        >>> import gymnasium as gym, numpy as np
        >>> envs = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
        >>> stats = random_agent_obs_stats(envs, 64, np.random.default_rng(0), merge_every=32)
        >>> stats.mean.shape, round(stats.count)
        (torch.Size([4]), 128)
        >>> envs.close()
    """
    num_steps = check_int("num_steps", num_steps, minimum=0)
    merge_every = check_int("merge_every", merge_every)
    space = envs.single_observation_space
    if obs_rms is None:
        obs_rms = RunningMeanStd(tuple(space.shape))
    elif tuple(obs_rms.mean.shape) != tuple(space.shape):
        raise ValueError(f"obs_rms has shape {tuple(obs_rms.mean.shape)}, the observations "
                         f"{tuple(space.shape)}")
    if num_steps == 0:
        return obs_rms
    envs.reset(seed=int(rng.integers(2**31 - 1)))
    pending: list[Any] = []
    for step in range(num_steps):
        actions = random_actions(envs.single_action_space, envs.num_envs, rng)
        obs = envs.step(actions)[0]
        pending.append(np.asarray(obs))
        if len(pending) == merge_every or step == num_steps - 1:
            batch = np.concatenate(pending).reshape(-1, *space.shape)
            obs_rms.update(torch.from_numpy(batch))
            pending = []
    return obs_rms
