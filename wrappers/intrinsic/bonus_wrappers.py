"""RND and ICM as Gymnasium vector-env wrappers, one bonus each, on
:class:`~wrappers.intrinsic.wrapper.IntrinsicBonusWrapper`.

Each builds its networks for the env's spaces (or takes the caller's), computes its bonus on
every rollout with its core function (:func:`~wrappers.intrinsic.core.compute_rnd`,
:func:`~wrappers.intrinsic.core.compute_icm`) and fits the networks after it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from gymnasium.vector import VectorEnv

from wrappers.intrinsic.bonus_trainer import ICMLoss, RNDLoss
from wrappers.intrinsic.core import compute_icm, compute_rnd, merge_observations
from wrappers.intrinsic.encoders import observation_kind
from wrappers.intrinsic.icm import ICMNetworks
from wrappers.intrinsic.result import IntrinsicResult
from wrappers.intrinsic.rnd import RNDNetworks
from wrappers.intrinsic.running_stats import RunningMeanStd
from wrappers.intrinsic.wrapper import IntrinsicBonusWrapper
from wrappers.pome_data import Rollout
from wrappers.validation import check_module, check_positive, check_unit_interval

__all__ = ["ICMVectorWrapper", "RNDVectorWrapper"]


class RNDVectorWrapper(IntrinsicBonusWrapper):
    """Random Network Distillation's bonus on a vector env's rollouts, in ``info[info_key]``.

    The bonus of a step is the predictor's error on the true next observation, normalised by
    ``obs_rms`` and clipped to ±5, then divided by the running std of its per-env discounted
    sum (:func:`~wrappers.intrinsic.core.compute_rnd`). After each rollout's bonus, ``obs_rms``
    merges the rollout's next observations and the predictor is fitted on
    ``update_proportion`` of each minibatch (CleanRL's ``ppo_rnd_envpool.py``'s order). What
    ``info[info_key]`` holds, the episodes and the other arguments:
    :class:`~wrappers.intrinsic.wrapper.IntrinsicBonusWrapper`.

    Example (CartPole, 2 envs, rollouts of 8 steps, the observation statistics started from
    32 random steps, a constant intrinsic critic):

        >>> import gymnasium as gym, numpy as np, torch
        >>> from wrappers.intrinsic import RNDVectorWrapper, random_agent_obs_stats
        >>> envs = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync",
        ...     vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
        >>> obs_rms = random_agent_obs_stats(envs, 32, np.random.default_rng(0))
        >>> envs = RNDVectorWrapper(envs, int_value_fn=lambda obs: torch.zeros(len(obs)),
        ...                         obs_rms=obs_rms, num_steps=8, feature_dim=16, seed=0)
        >>> obs, info = envs.reset(seed=0)
        >>> for step in range(8):
        ...     obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        >>> bonus = info["intrinsic"]
        >>> bonus["intrinsic_rewards"].shape, bonus["intrinsic_advantages"].dtype
        ((8, 2), dtype('float32'))
        >>> bool(info["_intrinsic"].all()), bool(np.isfinite(bonus["bonus_train_loss"]))
        (True, True)
        >>> envs.close()

    Args:
        env: the vector env; its observations a 1-d ``Box`` or a small channels-last grid
            (:func:`~wrappers.intrinsic.encoders.observation_kind`).
        networks: the target and predictor, or ``None``: an
            :class:`~wrappers.intrinsic.rnd.RNDNetworks` of ``feature_dim`` for the
            observation space, its weights drawn from ``seed``.
        feature_dim: the width of the default networks' output (CleanRL's 512).
        obs_rms: the predictor input's statistics to start from (e.g.
            :func:`~wrappers.intrinsic.random_agent.random_agent_obs_stats`'s); ``None``:
            fresh ones (mean 0, variance 1).
        update_proportion: the share of each minibatch that trains the predictor, in (0, 1].
        **options: :class:`~wrappers.intrinsic.wrapper.IntrinsicBonusWrapper`'s arguments.

    Raises:
        UnsupportedObservationSpace: no encoder for the observation space
            (:class:`~wrappers.intrinsic.encoders.UnsupportedObservationSpace`, a ``ValueError``).
        ValueError: an argument is out of range, or ``obs_rms`` has another shape than the
            observations.
    """

    def __init__(
        self,
        env: VectorEnv,
        *,
        networks: torch.nn.Module | None = None,
        feature_dim: int = 512,
        obs_rms: RunningMeanStd | None = None,
        update_proportion: float = 0.25,
        **options: Any,
    ) -> None:
        observation_kind(env.single_observation_space)
        super().__init__(env, **options)
        update_proportion = check_unit_interval("update_proportion", update_proportion)
        check_positive("update_proportion", update_proportion)
        shape = tuple(env.single_observation_space.shape or ())
        if obs_rms is not None and tuple(obs_rms.mean.shape) != shape:
            raise ValueError(f"obs_rms has shape {tuple(obs_rms.mean.shape)}, the observations "
                             f"{shape}")
        self.networks: torch.nn.Module = (
            RNDNetworks(env.single_observation_space, self.init_generator, feature_dim)
            if networks is None else check_module("networks", networks))
        self.obs_rms = obs_rms if obs_rms is not None else RunningMeanStd(shape)
        """The predictor input's running mean and variance per observation feature."""
        self._init_trainer(RNDLoss(self.networks, self.obs_rms, update_proportion))  # type: ignore[arg-type]

    def _compute(self, rollout: Rollout, int_values: torch.Tensor | None,
                 int_next_values: torch.Tensor | None) -> IntrinsicResult:
        return compute_rnd(
            rollout, self.networks, self.obs_rms, self.returns_filter,  # type: ignore[arg-type]
            self.returns_rms, int_value_fn=self.int_value_fn, int_values=int_values,
            int_next_values=int_next_values, int_gamma=self.int_gamma,
            gae_lambda=self.gae_lambda, batch_size=self.value_batch_size)

    def _before_fit(self, rollout: Rollout) -> None:
        merge_observations(self.obs_rms, rollout)

    def _extra_state(self) -> dict[str, Any]:
        return {"obs_rms": self.obs_rms.state_dict()}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        self.obs_rms.load_state_dict(state["obs_rms"])


class ICMVectorWrapper(IntrinsicBonusWrapper):
    """The Intrinsic Curiosity Module's bonus on a vector env's rollouts, in ``info[info_key]``.

    The bonus of a step is the forward model's error in feature space, ``η/2 ‖φ̂(s') −
    φ(s')‖²``, divided by the running std of its per-env discounted sum
    (:func:`~wrappers.intrinsic.core.compute_icm`); after it, the encoder, inverse and forward
    models are fitted on ``(1 − β) L_I + β L_F``. What ``info[info_key]`` holds, the episodes
    and the other arguments: :class:`~wrappers.intrinsic.wrapper.IntrinsicBonusWrapper`.

    Example (above a :class:`wrappers.PomeVectorWrapper` of the same rollout length, the
    combined advantage ``Â = c_ext Â^POME + c_int Â^int`` in ``info["intrinsic"]["advantages"]``):

        >>> import gymnasium as gym, numpy as np, torch
        >>> from wrappers import PomeVectorWrapper
        >>> from wrappers.intrinsic import ICMVectorWrapper
        >>> envs = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync",
        ...     vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
        >>> critic = lambda obs: torch.zeros(len(obs))
        >>> envs = PomeVectorWrapper(envs, critic, num_steps=8, seed=0)
        >>> envs = ICMVectorWrapper(envs, int_value_fn=critic, extrinsic_key="pome",
        ...                         ext_coef=1.0, int_coef=0.5, num_steps=8, seed=0)
        >>> obs, info = envs.reset(seed=0)
        >>> for step in range(8):
        ...     obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        >>> pome, icm = info["pome"], info["intrinsic"]
        >>> expected = pome["advantages"] + 0.5 * icm["intrinsic_advantages"]
        >>> bool(np.allclose(icm["advantages"], expected))
        True
        >>> envs.close()

    Args:
        env: the vector env; a ``Discrete`` action space, and observations a 1-d ``Box`` or a
            small channels-last grid.
        networks: ``φ`` and the two models, or ``None``: an
            :class:`~wrappers.intrinsic.icm.ICMNetworks` of ``feature_dim`` for the spaces,
            its weights drawn from ``seed``.
        feature_dim: the width of the default networks' features.
        eta: ``η > 0``, the raw bonus's scale (the normalisation divides it out).
        beta: ``β`` in [0, 1], the forward loss's weight (the paper's 0.2).
        **options: :class:`~wrappers.intrinsic.wrapper.IntrinsicBonusWrapper`'s arguments.

    Raises:
        UnsupportedObservationSpace: no encoder for the observation space (a ``ValueError``).
        ValueError: an argument is out of range, or the action space is not ``Discrete``.
    """

    def __init__(
        self,
        env: VectorEnv,
        *,
        networks: torch.nn.Module | None = None,
        feature_dim: int = 64,
        eta: float = 1.0,
        beta: float = 0.2,
        **options: Any,
    ) -> None:
        observation_kind(env.single_observation_space)
        super().__init__(env, **options)
        self.eta = check_positive("eta", eta)
        beta = check_unit_interval("beta", beta)
        self.networks: torch.nn.Module = (
            ICMNetworks(env.single_observation_space, env.single_action_space,
                        self.init_generator, feature_dim)
            if networks is None else check_module("networks", networks))
        self._init_trainer(ICMLoss(self.networks, beta))  # type: ignore[arg-type]

    def _compute(self, rollout: Rollout, int_values: torch.Tensor | None,
                 int_next_values: torch.Tensor | None) -> IntrinsicResult:
        return compute_icm(
            rollout, self.networks, self.returns_filter, self.returns_rms,  # type: ignore[arg-type]
            eta=self.eta, int_value_fn=self.int_value_fn, int_values=int_values,
            int_next_values=int_next_values, int_gamma=self.int_gamma,
            gae_lambda=self.gae_lambda, batch_size=self.value_batch_size)
