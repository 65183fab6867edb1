"""The learner's env stack: raw envs → observation normalisation → POME wrapper.

:class:`EnvStack` builds the layers over the raw vector envs of
:func:`~pome_cli.envs.factory.make_envs` as a config says, and owns what spans them:

* :meth:`EnvStack.start`: the observations the first rollout of a ``train()`` starts from,
  after a reset: the normalisation statistics as saved (by a checkpoint, or by the rollouts
  this stack has collected), the games in progress where the envs could give their state
  (:mod:`pome_cli.envs.env_state`);
* :meth:`EnvStack.end_rollout`: the rollout's observations and returns folded into the
  statistics (:meth:`~pome_cli.envs.normalization.RolloutNormalization.end_rollout`), the
  next rollout started from the current observations normalised with the new ones, and the
  games' state captured;
* :meth:`EnvStack.state_dict` / :meth:`EnvStack.load_state_dict`: the checkpoint's
  ``wrapper``, ``env_state`` and ``normalization`` entries.

The rollout itself steps the top layer, :attr:`EnvStack.pome` (the
:class:`~wrappers.PomeVectorWrapper`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium.vector import VectorEnv

from pome_cli.envs import env_state
from pome_cli.envs.normalization import RolloutNormalization
from pome_cli.runs.config import Config
from wrappers import PomeVectorWrapper

__all__ = ["EnvStack"]


class EnvStack:
    """The raw envs, their normalisation (``env.normalize_obs``, ``env.normalize_reward``;
    ``None`` without either) and the POME wrapper on top.

    Args:
        raw: the vector envs of :func:`~pome_cli.envs.factory.make_envs`.
        cfg: the run's config (``env.*`` normalisation, ``ppo.num_steps``, ``gamma``,
            ``gae_lambda``, the learning rate, and ``pome.*``).
        value_fn: the critic ``V(s)`` the wrapper evaluates.
        device: where the wrapper's tensors and dynamics model live.
        seed: the wrapper's seed (its model's initial weights and minibatches).
        autocast_dtype: bf16, or ``None`` (float32).
        model_compile_mode: ``torch.compile`` mode of the dynamics model's training loss.
        model_fit: the wrapper's ``model_fit``: ``"inline"``, ``"background"`` or
            ``"process"``.

    Raises:
        ValueError: the normalisation or the wrapper cannot handle the envs' spaces.
    """

    def __init__(
        self,
        raw: VectorEnv,
        cfg: Config,
        value_fn: Callable[[torch.Tensor], torch.Tensor],
        *,
        device: torch.device,
        seed: int,
        autocast_dtype: torch.dtype | None,
        model_compile_mode: str,
        model_fit: str = "inline",
    ) -> None:
        self.raw = raw
        self.normalization: RolloutNormalization | None = None
        """Observation normalisation and reward scaling, over the raw envs."""
        env = cfg.env
        if env.normalize_obs or env.normalize_reward:
            self.normalization = RolloutNormalization(
                raw,
                gamma=cfg.ppo.gamma,
                normalize_obs=env.normalize_obs,
                normalize_reward=env.normalize_reward,
                obs_clip=env.obs_clip,
                reward_clip=env.reward_clip,
            )
        pome = cfg.pome
        self.pome = PomeVectorWrapper(
            self.normalization if self.normalization is not None else raw,
            value_fn,
            num_steps=cfg.ppo.num_steps,
            gamma=cfg.ppo.gamma,
            gae_lambda=cfg.ppo.gae_lambda,
            alpha=pome.alpha,
            target=pome.target,
            model_lr=pome.model_lr if pome.model_lr is not None else cfg.ppo.learning_rate,
            model_epochs=pome.model_epochs,
            model_minibatches=pome.model_minibatches,
            model_loss_coef=pome.model_loss_coef,
            model_max_grad_norm=pome.model_max_grad_norm,
            frame_prediction=pome.frame_prediction,
            clip_bonus=pome.clip_bonus,
            model_objective=pome.model_objective,
            device=device,
            seed=seed,
            autocast_dtype=autocast_dtype,
            model_compile_mode=model_compile_mode,
            model_fit=model_fit,
        )
        """The POME wrapper: what a rollout steps."""
        model = self.pome.dynamics_model
        frames = len(raw.single_observation_space.shape) == 3
        if cfg.channels_last and frames and hasattr(model, "use_channels_last"):
            model.use_channels_last()  # type: ignore[union-attr]
        self.env_state: dict[str, Any] | None = None
        """The envs' state at the last rollout boundary, as plain data; ``None`` where the
        envs cannot give it (they then restart on resume)."""
        self._saved_normalization: dict[str, Any] | None = None
        self._rollout_ended = False

    def pome_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """The wrapper's results for the rollout whose last step returned ``info``:
        ``advantages``, ``returns``, ``values``, ``valid`` and the POME diagnostics."""
        return info[self.pome.info_key]

    def start(self, seed: int) -> np.ndarray:
        """Resets the envs (``seed``) and returns the observations the next rollout starts
        from: normalised with the statistics as saved, where a checkpoint was loaded or a
        rollout has ended (the reset's observations are no rollout's), and those of the saved
        games in progress where the envs could give their state (else new games)."""
        norm = self.normalization
        saved = self._saved_normalization
        if saved is None and norm is not None and self._rollout_ended:
            saved = norm.state_dict()  # a second start in this process
        next_obs, _ = self.pome.reset(seed=seed)
        if norm is not None and saved is not None:
            norm.load_state_dict(saved)
            self._saved_normalization = None
            next_obs = norm.normalise(norm.last_raw_obs)
            self.pome.continue_from(next_obs)
        if self.env_state is not None:
            next_obs = env_state.restore(self.raw, self.env_state)
            self.pome.continue_from(next_obs)
        else:
            self.env_state = env_state.capture(self.raw, next_obs)
        return next_obs

    def end_rollout(self, next_obs: np.ndarray) -> np.ndarray:
        """Ends a rollout whose last step returned ``next_obs``; returns the observations the
        next rollout starts from.

        The rollout's advantages and model training are done: its raw observations and
        returns go into the normalisation statistics, and the next rollout starts from the
        current observations normalised with the new ones. The games' state is captured.
        """
        if self.normalization is not None:
            next_obs = self.normalization.end_rollout()
            self.pome.continue_from(next_obs)
        self._rollout_ended = True
        self.env_state = env_state.capture(self.raw, next_obs)
        return next_obs

    # ----------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The checkpoint's entries of the stack: ``wrapper`` (the model, its optimizer and
        generator, α and the model's learning rate), ``env_state`` and ``normalization``."""
        return {
            "wrapper": self.pome.state_dict(),
            "env_state": self.env_state,
            "normalization": (
                None if self.normalization is None else self.normalization.state_dict()
            ),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`'s entries of a checkpoint (``state``: the whole
        checkpoint). The normalisation statistics take effect at :meth:`start`."""
        self.pome.load_state_dict(state["wrapper"])
        self.env_state = state.get("env_state")
        if self.normalization is not None:
            saved = state.get("normalization")
            if saved is None:
                raise ValueError("the checkpoint holds no normalisation statistics")
            self._saved_normalization = saved

    def close(self) -> None:
        self.pome.close()
