"""POME as a Gymnasium vector-env wrapper.

:class:`PomeVectorWrapper` records the transitions that pass through it, and every
``num_steps`` steps it computes the rollout's POME advantages (see :mod:`wrappers.pome_math`
for the equations) and trains its dynamics model on the rollout. The results arrive in
``info[info_key]``, so any PPO loop can use them in place of its own GAE.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from torch import nn

from wrappers import pome_math
from wrappers.dynamics_models import build_dynamics_model, observation_scale

__all__ = ["TARGETS", "PomeVectorWrapper"]

TARGETS = ("pome", "model_free", "model_based")
"""The advantage targets the wrapper computes: POME, plain GAE, model-based PPO."""

ValueFn = Callable[[torch.Tensor], torch.Tensor]


def _check_unit_interval(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value}")
    return value


def _check_positive_int(name: str, value: int, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


class PomeVectorWrapper(VectorWrapper):
    """Adds POME's model-based exploration bonus to the advantages of a vector env's rollouts.

    The wrapper watches ``step()``. Every ``num_steps``-th call (counted from ``reset()``) it
    evaluates ``value_fn`` on the rollout's states, its dynamics model ``(r̂, T̂)`` on the
    rollout's state-action pairs, computes

    * ``Q_f = r_t + γ(1 − terminated_t) V(s_{t+1})`` and ``δ_t = Q_f − V(s_t)``,
    * ``Q_b = r̂(s_t, a_t) + γ(1 − terminated_t) V(T̂(s_t, a_t))``,
    * ``ε_t = |Q_b − Q_f|``, ``ε̄ = median(ε)`` over the rollout,
    * ``δ^POME_t = δ_t + α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)``,
    * ``Â_t = Σ_j (γλ)^j δ^POME_{t+j}`` within each episode, ``returns = Â_t + V(s_t)``,

    then trains the dynamics model on the rollout (so a rollout's bonus comes from the model
    as it was before it saw that rollout) and returns everything in ``info[info_key]``: a dict
    of ``(num_steps, num_envs)`` float32 arrays ``advantages``, ``returns``, ``values``,
    ``td_errors`` (δ), ``pome_td_errors`` (δ^POME), ``model_free_targets`` (Q_f),
    ``model_based_targets`` (Q_b), ``discrepancies`` (ε), ``bonuses``, ``valid`` (bool), and
    the scalars ``discrepancy_median`` (ε̄), ``alpha``, ``model_loss`` (L_T of the model that
    made the bonuses, on this rollout, before training on it), ``reward_model_loss`` (L_r,
    likewise), ``model_train_loss`` (the mean training loss of this rollout's update), and
    the wall times ``advantage_time_s`` (value passes, model predictions and the math) and
    ``model_train_time_s``.
    ``info["_" + info_key]`` is the per-env mask, all ``True`` on those steps; on the other
    steps the key is absent.

    Episodes: ``terminated`` removes the bootstrap, ``truncated`` keeps it from the true final
    observation (``info["final_obs"]`` under ``SAME_STEP`` autoreset, as a Gymnasium object
    array with its ``_final_obs`` mask or as a dense array such as ale-py's
    ``AtariVectorEnv`` returns); both cut the advantage sum. Under ``NEXT_STEP`` autoreset the
    step after an episode end is the reset, not a transition: it is ``valid = False``, its
    advantage is zero, and it is left out of the median and of model training. ``DISABLED``
    autoreset is refused.

    ``target="model_free"`` gives standard GAE (no model is built); ``target="model_based"``
    gives the paper's model-based PPO, GAE over ``δ̃_t = Q_b − V(s_t)``. Quantities a target
    does not define (ε without a model) are NaN.

    A learner that already computes ``V(s_t)`` in its policy forward pass can hand those
    numbers over with :meth:`provide_values` before each ``step()``; the wrapper then skips
    that value pass (the numbers must come from the same ``value_fn``).

    Example (CartPole, 4 envs, rollouts of 16 steps, a constant critic):

        >>> import gymnasium as gym
        >>> import torch
        >>> from wrappers import PomeVectorWrapper
        >>> envs = gym.make_vec("CartPole-v1", num_envs=4, vectorization_mode="sync",
        ...     vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
        >>> envs = PomeVectorWrapper(envs, lambda obs: torch.zeros(len(obs)),
        ...                          num_steps=16, seed=0)
        >>> obs, info = envs.reset(seed=0)
        >>> for step in range(16):
        ...     obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        >>> rollout = info["pome"]
        >>> rollout["advantages"].shape, rollout["returns"].dtype, bool(info["_pome"].all())
        ((16, 4), dtype('float32'), True)
        >>> envs.close()

    Args:
        env: the vector env to wrap (``SAME_STEP`` or ``NEXT_STEP`` autoreset).
        value_fn: ``V``: float observations ``(B, *obs_shape)`` in the observation's own
            units, on ``device`` → ``(B,)`` or ``(B, 1)`` values. Called under ``no_grad``.
        num_steps: rollout length ``k``.
        gamma: discount ``γ`` in ``[0, 1]``.
        gae_lambda: ``λ`` in ``[0, 1]``.
        alpha: bonus coefficient ``α >= 0``; an attribute a learner may change between rollouts.
        target: ``"pome"``, ``"model_free"`` or ``"model_based"``.
        dynamics_model: a module with ``forward(obs_float, actions) -> (next_obs_pred,
            reward_pred)`` in observation units, or ``None`` for the default of the spaces
            (:func:`wrappers.dynamics_models.build_dynamics_model`). It may also define
            ``training_errors(obs_float, actions, next_obs) -> (per-sample L_T, reward_pred)``,
            equal to the wrapper's own ``L_T`` up to terms without gradient; the wrapper
            then trains with it (the default frame model does, to skip its copied frames).
        model_lr: Adam learning rate of the dynamics model; an attribute a learner may anneal.
        model_epochs: passes over each rollout when training the model; 0 freezes it.
        model_minibatches: minibatches per pass.
        model_loss_coef: ``c_T``: the model is trained on ``c_T · (L_T + L_r)``.
        model_max_grad_norm: clip the model's gradient norm to this, or ``None``.
        frame_prediction: for the default frame model, ``"newest"`` (predict the newest frame,
            copy the known ones through) or ``"all"``.
        device: where the model and value passes run.
        info_key: the info key of the results; refused if the inner env already uses it.
        seed: seeds the default model's initial weights and the minibatch shuffling.
        value_batch_size: largest batch handed to ``value_fn`` and to the model at once.
        autoreset_mode: overrides ``env.metadata["autoreset_mode"]`` when the env has none.
        autocast_dtype: run the dynamics model under ``torch.autocast`` with this dtype
            (e.g. ``torch.bfloat16``); losses and all outputs stay float32. ``None``: fp32.

    Raises:
        ValueError: an argument is out of range, the target is unknown, the autoreset mode is
            ``DISABLED``, or the default model cannot handle the spaces.
        TypeError: ``value_fn`` is not callable or ``dynamics_model`` is not a module.
    """

    def __init__(
        self,
        env: VectorEnv,
        value_fn: ValueFn,
        *,
        num_steps: int = 128,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        alpha: float = 0.1,
        target: str = "pome",
        dynamics_model: nn.Module | None = None,
        model_lr: float = 2.5e-4,
        model_epochs: int = 4,
        model_minibatches: int = 4,
        model_loss_coef: float = 2.0,
        model_max_grad_norm: float | None = None,
        frame_prediction: str = "newest",
        device: str | torch.device = "cpu",
        info_key: str = "pome",
        seed: int | None = None,
        value_batch_size: int = 1024,
        autoreset_mode: AutoresetMode | None = None,
        autocast_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(env)
        if not callable(value_fn):
            raise TypeError(f"value_fn must be callable, got {type(value_fn).__name__}")
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; expected one of {', '.join(TARGETS)}")
        if not isinstance(info_key, str) or not info_key:
            raise ValueError("info_key must be a non-empty string")
        self.value_fn = value_fn
        self.num_steps = _check_positive_int("num_steps", num_steps)
        self.gamma = _check_unit_interval("gamma", gamma)
        self.gae_lambda = _check_unit_interval("gae_lambda", gae_lambda)
        self.target = target
        self.model_epochs = _check_positive_int("model_epochs", model_epochs, minimum=0)
        self.model_minibatches = _check_positive_int("model_minibatches", model_minibatches)
        self.model_loss_coef = float(model_loss_coef)
        if not math.isfinite(self.model_loss_coef) or self.model_loss_coef < 0:
            raise ValueError(f"model_loss_coef must be >= 0, got {model_loss_coef}")
        if model_max_grad_norm is not None and not model_max_grad_norm > 0:
            raise ValueError(f"model_max_grad_norm must be > 0, got {model_max_grad_norm}")
        self.model_max_grad_norm = model_max_grad_norm
        self.value_batch_size = _check_positive_int("value_batch_size", value_batch_size)
        if autocast_dtype not in (None, torch.bfloat16, torch.float16):
            raise ValueError(
                f"autocast_dtype must be None, bfloat16 or float16, got {autocast_dtype}"
            )
        self.autocast_dtype = autocast_dtype
        self.info_key = info_key
        self.device = torch.device(device)
        self.alpha = alpha

        mode = env.metadata.get("autoreset_mode", autoreset_mode)
        if mode is None:
            raise ValueError(
                "the env's metadata has no 'autoreset_mode'; pass autoreset_mode=SAME_STEP or "
                "NEXT_STEP to say how it resets"
            )
        mode = AutoresetMode(mode)
        if mode == AutoresetMode.DISABLED:
            raise ValueError(
                "PomeVectorWrapper needs an env that resets itself: autoreset mode DISABLED is "
                "not supported, use SAME_STEP (recommended) or NEXT_STEP"
            )
        self.autoreset_mode = mode

        self._generator = torch.Generator()
        self._generator.manual_seed(
            seed if seed is not None else int(np.random.SeedSequence().entropy % 2**63)
        )
        self.dynamics_model: nn.Module | None = None
        self.model_optimizer: torch.optim.Optimizer | None = None
        if target != "model_free":
            if dynamics_model is None:
                with torch.random.fork_rng(devices=[]):
                    if seed is not None:
                        torch.manual_seed(seed)
                    dynamics_model = build_dynamics_model(
                        env.single_observation_space,
                        env.single_action_space,
                        frame_prediction=frame_prediction,
                    )
            elif not isinstance(dynamics_model, nn.Module):
                raise TypeError(
                    "dynamics_model must be a torch.nn.Module, got "
                    f"{type(dynamics_model).__name__}"
                )
            self.dynamics_model = dynamics_model.to(self.device)
            if any(p.requires_grad for p in self.dynamics_model.parameters()):
                self.model_optimizer = torch.optim.Adam(
                    self.dynamics_model.parameters(), lr=model_lr, eps=1e-5
                )
        self._model_lr = float(model_lr)
        self._obs_scale = observation_scale(env.single_observation_space)
        self._allocate()

    # ------------------------------------------------------------------ public attributes
    @property
    def alpha(self) -> float:
        """The bonus coefficient ``α``; a learner may change it between rollouts."""
        return self._alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        value = float(value)
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"alpha must be >= 0, got {value}")
        self._alpha = value

    @property
    def model_lr(self) -> float:
        """The dynamics model's learning rate; setting it updates the optimizer."""
        return self._model_lr

    @model_lr.setter
    def model_lr(self, value: float) -> None:
        self._model_lr = float(value)
        if self.model_optimizer is not None:
            for group in self.model_optimizer.param_groups:
                group["lr"] = self._model_lr

    @property
    def rollout_step(self) -> int:
        """How many steps of the current rollout have been taken (0 right after one ends)."""
        return self._t

    def provide_values(self, values: np.ndarray | torch.Tensor) -> None:
        """Hands over ``V(s_t)`` of the current observations, shape ``(num_envs,)``.

        Call it before the ``step()`` that acts from these observations. The wrapper then uses
        these numbers instead of evaluating ``value_fn`` on them again.
        """
        if isinstance(values, torch.Tensor):
            values = values.detach().to("cpu", torch.float32).numpy()
        values = np.asarray(values, dtype=np.float32).reshape(-1)
        if values.shape != (self.num_envs,):
            raise ValueError(f"expected {self.num_envs} values, got shape {values.shape}")
        self._provided_values[self._t] = values
        self._provided[self._t] = True

    # ------------------------------------------------------------------------ env API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Resets the envs and starts a new rollout."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._check_info(info)
        self._t = 0
        self._started = True
        self._obs[0] = obs
        self._prev_done[:] = False
        self._provided[:] = False
        self._final_obs.clear()
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Steps the envs; on the last step of a rollout, adds ``info[info_key]``."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        self._check_info(info)
        t = self._t
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        self._actions[t] = np.asarray(actions).reshape(self._actions.shape[1:])
        self._rewards[t] = rewards
        self._terminated[t] = terminated
        self._truncated[t] = truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._valid[t] = ~self._prev_done
        else:
            self._valid[t] = True
            if dones.any():
                self._record_final_obs(t, dones, info)
        self._obs[t + 1] = obs
        self._prev_done[:] = dones
        self._t = t + 1
        if self._t == self.num_steps:
            info = dict(info)
            info[self.info_key] = self._finish_rollout()
            info["_" + self.info_key] = np.ones(self.num_envs, dtype=bool)
            self._obs[0] = self._obs[self.num_steps]
            self._provided[:] = False
            self._final_obs.clear()
            self._t = 0
        return obs, rewards, terminated, truncated, info

    # ------------------------------------------------------------------------ internals
    def _allocate(self) -> None:
        space = self.env.single_observation_space
        n, k = self.num_envs, self.num_steps
        obs_dtype = space.dtype if space.dtype is not None else np.float32
        self._obs = np.zeros((k + 1, n, *space.shape), dtype=obs_dtype)
        action_space = self.env.single_action_space
        action_dtype = action_space.dtype if action_space.dtype is not None else np.int64
        self._actions = np.zeros((k, n, *action_space.shape), dtype=action_dtype)
        self._rewards = np.zeros((k, n), dtype=np.float32)
        self._terminated = np.zeros((k, n), dtype=bool)
        self._truncated = np.zeros((k, n), dtype=bool)
        self._valid = np.ones((k, n), dtype=bool)
        self._prev_done = np.zeros(n, dtype=bool)
        self._provided_values = np.zeros((k, n), dtype=np.float32)
        self._provided = np.zeros(k, dtype=bool)
        self._final_obs: dict[tuple[int, int], np.ndarray] = {}
        self._t = 0
        self._started = False

    def _check_info(self, info: dict[str, Any]) -> None:
        if self.info_key in info:
            raise ValueError(
                f"info key {self.info_key!r} is already used by the wrapped env; pass another "
                "info_key"
            )

    def _record_final_obs(self, t: int, dones: np.ndarray, info: dict[str, Any]) -> None:
        if "final_obs" not in info:
            raise RuntimeError(
                "a SAME_STEP env ended an episode without info['final_obs']; the true final "
                "observation is needed to bootstrap truncations and to train the model"
            )
        final_obs = info["final_obs"]
        mask = np.asarray(info.get("_final_obs", dones), dtype=bool)
        if (dones & ~mask).any():
            raise RuntimeError(
                f"envs {np.flatnonzero(dones & ~mask).tolist()} ended an episode but "
                "info['_final_obs'] does not mark their final observation"
            )
        for i in np.flatnonzero(dones):
            self._final_obs[(t, int(i))] = np.array(final_obs[i], copy=True)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    def _values_of(self, obs: torch.Tensor) -> torch.Tensor:
        """``V`` of a batch of observations, in chunks of ``value_batch_size``."""
        out = []
        with torch.no_grad():
            for chunk in obs.split(self.value_batch_size):
                v = self.value_fn(chunk.float())
                v = torch.as_tensor(v, device=self.device, dtype=torch.float32).reshape(-1)
                if v.numel() != chunk.shape[0]:
                    raise ValueError(
                        f"value_fn returned {v.numel()} values for {chunk.shape[0]} observations"
                    )
                out.append(v)
        return torch.cat(out) if out else torch.zeros(0, device=self.device)

    def _model_evaluation(
        self, obs: torch.Tensor, actions: torch.Tensor, true_next: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per sample: ``V(T̂(s, a))``, ``r̂(s, a)`` and ``L_T`` against the true next state.

        In chunks of ``value_batch_size``, without gradients; a chunk's predicted states are
        valued and compared while they are at hand, and never gathered for the whole rollout.
        """
        assert self.dynamics_model is not None
        values, rewards, errors = [], [], []
        size = self.value_batch_size
        with torch.no_grad():
            for o, a, nxt in zip(
                obs.split(size), actions.split(size), true_next.split(size), strict=True
            ):
                with self._autocast():
                    pred, reward = self.dynamics_model(o.float(), a)
                pred = pred.float()
                values.append(self._values_of(pred))
                rewards.append(reward.float().reshape(-1))
                errors.append(self._transition_errors(pred, nxt))
        return torch.cat(values), torch.cat(rewards), torch.cat(errors)

    def _finish_rollout(self) -> dict[str, Any]:
        started = time.perf_counter()
        k, n = self.num_steps, self.num_envs
        dev = self.device
        obs = torch.from_numpy(self._obs).to(dev)
        obs_shape = obs.shape[2:]
        flat_obs = obs[:k].reshape(k * n, *obs_shape)

        # V(s_t) for t = 0..k: the provided rows, and one batched pass over the rest.
        values_all = torch.empty((k + 1, n), device=dev)
        provided = torch.from_numpy(self._provided_values).to(dev)
        missing = [t for t in range(k) if not self._provided[t]] + [k]
        values_all[:k] = provided
        rows = torch.tensor(missing, device=dev)
        values_all[rows] = self._values_of(obs[rows].reshape(-1, *obs_shape)).reshape(-1, n)
        values = values_all[:k]

        rewards = torch.from_numpy(self._rewards).to(dev)
        terminated = torch.from_numpy(self._terminated).to(dev)
        truncated = torch.from_numpy(self._truncated).to(dev)
        valid = torch.from_numpy(self._valid).to(dev)
        validf = valid.float()

        # The true next state s_{t+1}: the next row, or the final observation of an episode.
        next_obs = obs[1:]
        next_values = values_all[1:].clone()
        next_values[terminated] = 0.0
        if self._final_obs:
            next_obs = next_obs.clone()
            keys = list(self._final_obs)
            finals = torch.from_numpy(np.stack([self._final_obs[key] for key in keys])).to(dev)
            t_idx = torch.tensor([key[0] for key in keys], device=dev)
            e_idx = torch.tensor([key[1] for key in keys], device=dev)
            next_obs[t_idx, e_idx] = finals.to(next_obs.dtype)
            trunc_sel = truncated[t_idx, e_idx]
            if bool(trunc_sel.any()):
                next_values[t_idx[trunc_sel], e_idx[trunc_sel]] = self._values_of(
                    finals[trunc_sel]
                )

        q_f = pome_math.model_free_target(rewards, next_values, terminated, self.gamma)
        td_errors = pome_math.td_error(q_f, values) * validf
        nan = torch.full_like(values, float("nan"))
        q_b, discrepancies = nan, nan
        median = torch.tensor(float("nan"), device=dev)
        bonuses = torch.zeros_like(values)
        model_loss = reward_model_loss = float("nan")
        flat_actions = (
            torch.from_numpy(self._actions).to(dev).reshape(k * n, *self._actions.shape[2:])
        )
        flat_next = next_obs.reshape(k * n, *obs_shape)
        flat_valid = valid.reshape(-1)

        if self.dynamics_model is not None:
            pred_values, pred_rewards, transition_err = self._model_evaluation(
                flat_obs, flat_actions, flat_next
            )
            q_b = pome_math.model_based_target(
                pred_rewards.reshape(k, n), pred_values.reshape(k, n), terminated, self.gamma
            )
            discrepancies = pome_math.discrepancy(q_b, q_f) * validf
            if bool(flat_valid.any()):
                model_loss = float(transition_err[flat_valid].mean())
                reward_err = (pred_rewards - rewards.reshape(-1)) ** 2
                reward_model_loss = float(reward_err[flat_valid].mean())

        if self.target == "pome":
            median = pome_math.discrepancy_median(discrepancies, valid)
            bonuses = pome_math.exploration_bonus(discrepancies, median, td_errors, self.alpha)
            deltas = pome_math.pome_td_error(td_errors, bonuses)
        elif self.target == "model_based":
            deltas = pome_math.td_error(q_b, values) * validf
        else:
            deltas = td_errors
        deltas = deltas * validf

        episode_continues = ~(terminated | truncated)
        advantages = pome_math.generalized_advantages(
            deltas, episode_continues, valid, self.gamma, self.gae_lambda
        )
        returns = pome_math.value_targets(advantages, values)

        train_started = time.perf_counter()
        model_train_loss = float("nan")
        if self.model_optimizer is not None and self.model_epochs > 0 and bool(flat_valid.any()):
            model_train_loss = self._train_model(
                flat_obs, flat_actions, flat_next, rewards.reshape(-1), flat_valid
            )

        train_time = time.perf_counter() - train_started

        def host(x: torch.Tensor) -> np.ndarray:
            return x.detach().to("cpu", torch.float32).numpy()

        result = {
            "advantages": host(advantages),
            "returns": host(returns),
            "values": host(values),
            "td_errors": host(td_errors),
            "pome_td_errors": host(deltas),
            "model_free_targets": host(q_f * validf),
            "model_based_targets": host(q_b * validf),
            "discrepancies": host(discrepancies),
            "bonuses": host(bonuses),
            "valid": self._valid.copy(),
            "discrepancy_median": float(median),
            "alpha": self.alpha,
            "model_loss": model_loss,
            "reward_model_loss": reward_model_loss,
            "model_train_loss": model_train_loss,
        }
        result["model_train_time_s"] = train_time
        result["advantage_time_s"] = time.perf_counter() - started - train_time
        return result

    def _transition_errors(self, pred_next: torch.Tensor, true_next: torch.Tensor) -> torch.Tensor:
        """Per-sample ``L_T``: the mean squared error of ``T̂`` on observations scaled to [0, 1].

        ``mean(((p − s) / scale)²) = mean((p − s)²) / scale²``; uint8 states are promoted to
        float inside the subtraction, without a converted copy.
        """
        pred_next = pred_next.float()
        if true_next.dtype == torch.bool:
            true_next = true_next.to(pred_next.dtype)
        squared = (pred_next - true_next).square().flatten(1).mean(dim=1)
        return squared / (self._obs_scale * self._obs_scale)

    def _train_model(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        next_obs: torch.Tensor,
        rewards: torch.Tensor,
        valid: torch.Tensor,
    ) -> float:
        """Adam on ``c_T · (L_T + L_r)`` over the valid transitions of the rollout."""
        assert self.dynamics_model is not None and self.model_optimizer is not None
        indices = valid.nonzero().squeeze(1)
        count = indices.numel()
        minibatch = max(1, math.ceil(count / self.model_minibatches))
        # A model may compute its training errors more cheaply than predict-then-compare.
        training_errors = getattr(self.dynamics_model, "training_errors", None)
        losses = []
        for _ in range(self.model_epochs):
            order = indices[torch.randperm(count, generator=self._generator).to(indices.device)]
            for mb in order.split(minibatch):
                with self._autocast():
                    if training_errors is not None:
                        errors, pred_reward = training_errors(
                            obs[mb].float(), actions[mb], next_obs[mb]
                        )
                    else:
                        pred_next, pred_reward = self.dynamics_model(obs[mb].float(), actions[mb])
                        errors = self._transition_errors(pred_next, next_obs[mb])
                transition_loss = errors.float().mean()
                reward_loss = (pred_reward.float().reshape(-1) - rewards[mb]).pow(2).mean()
                loss = self.model_loss_coef * (transition_loss + reward_loss)
                self.model_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if self.model_max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(
                        self.dynamics_model.parameters(), self.model_max_grad_norm
                    )
                self.model_optimizer.step()
                losses.append(loss.detach())
        return float(torch.stack(losses).mean())

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The dynamics model, its optimizer, ``α``, the model lr and the shuffling RNG."""
        return {
            "dynamics_model": None
            if self.dynamics_model is None
            else self.dynamics_model.state_dict(),
            "model_optimizer": None
            if self.model_optimizer is None
            else self.model_optimizer.state_dict(),
            "alpha": self.alpha,
            "model_lr": self.model_lr,
            "generator": self._generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` saved."""
        if self.dynamics_model is not None and state.get("dynamics_model") is not None:
            self.dynamics_model.load_state_dict(state["dynamics_model"])
        if self.model_optimizer is not None and state.get("model_optimizer") is not None:
            self.model_optimizer.load_state_dict(state["model_optimizer"])
        self.alpha = state["alpha"]
        self.model_lr = state["model_lr"]
        self._generator.set_state(state["generator"])

