"""POME as a Gymnasium vector-env wrapper.

:class:`PomeVectorWrapper` records the transitions that pass through it, and every
``num_steps`` steps it hands the rollout to the core, :func:`wrappers.pome_core.compute_pome`
(the POME advantages; see :mod:`wrappers.pome_math` for the equations), then to
:class:`wrappers.model_trainer.DynamicsModelTrainer` (one update of the dynamics model). The
results arrive in ``info[info_key]``, so any PPO loop can use them in place of its own GAE.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from torch import nn

from wrappers.choices import MODEL_OBJECTIVES
from wrappers.dynamics_models import build_dynamics_model, observation_scale
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.pome_core import (
    TARGETS,
    Rollout,
    ValueFn,
    _check_autocast_dtype,
    _check_bool,
    _check_choice,
    _check_grad_norm,
    _check_non_negative,
    _check_positive_int,
    _check_unit_interval,
    batched_values,
    compute_pome,
)

__all__ = ["FORCED_ACTION_KEY", "TARGETS", "PomeVectorWrapper"]

FORCED_ACTION_KEY = "forced_action"
"""Info key of a per-env bool array an env may return: ``True`` where this step executed an
action of the env's own in place of the agent's (FIRE after a lost life, as ppo2's
``FireResetEnv`` does). Such a step is no decision of the agent (``Rollout.forced``): its
reward and discount belong to the decision before it in the same episode, it gets no
advantage, and the PPO loss and the model's training leave it out (``valid = False`` in the
result)."""


class _TrainerSetting:
    """A wrapper attribute that lives on its trainer, or on the wrapper when it has none."""

    def __init__(self, trainer_attr: str, check: Callable[[Any], Any]) -> None:
        self.trainer_attr = trainer_attr
        self.check = check

    def __set_name__(self, owner: type, name: str) -> None:
        self.private = "_" + name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        trainer = obj.__dict__.get("trainer")
        if trainer is not None:
            return getattr(trainer, self.trainer_attr)
        return obj.__dict__[self.private]

    def __set__(self, obj: Any, value: Any) -> None:
        value = self.check(value)
        obj.__dict__[self.private] = value
        trainer = obj.__dict__.get("trainer")
        if trainer is not None:
            setattr(trainer, self.trainer_attr, value)


class PomeVectorWrapper(VectorWrapper):
    """Adds POME's model-based exploration bonus to the advantages of a vector env's rollouts.

    The wrapper watches ``step()`` and records the transitions. Every ``num_steps``-th call
    (counted from ``reset()``) it builds the rollout's :class:`~wrappers.pome_core.Rollout`
    (``V(s_t)`` from :meth:`provide_values` or one batched pass of ``value_fn``) and hands it to
    :func:`~wrappers.pome_core.compute_pome`, which evaluates the dynamics model ``(r̂, T̂)`` on
    the rollout's state-action pairs and computes

    * ``Q_f = r_t + γ(1 − terminated_t) V(s_{t+1})`` and ``δ_t = Q_f − V(s_t)``,
    * ``Q_b = r̂(s_t, a_t) + γ(1 − terminated_t) V(T̂(s_t, a_t))``,
    * ``ε_t = |Q_b − Q_f|``, ``ε̄ = median(ε)`` over the rollout,
    * ``δ^POME_t = δ_t + α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)``,
    * ``Â_t = Σ_j (γλ)^j δ^POME_{t+j}`` within each episode, ``returns = Â_t + V(s_t)``,

    then trains the dynamics model on the rollout with its :attr:`trainer` (a
    :class:`~wrappers.model_trainer.DynamicsModelTrainer`; so a rollout's bonus comes from the
    model as it was before it saw that rollout) and returns everything in ``info[info_key]``
    (:meth:`~wrappers.pome_core.PomeResult.as_info`): a dict
    of ``(num_steps, num_envs)`` float32 arrays ``advantages``, ``returns``, ``values``,
    ``td_errors`` (δ), ``pome_td_errors`` (δ^POME), ``model_free_targets`` (Q_f),
    ``model_based_targets`` (Q_b), ``discrepancies`` (ε), ``reward_discrepancies``
    (|r̂ − r|) and ``value_discrepancies`` (γ|V(T̂) − V(s')|), ε's two parts, ``bonuses``,
    ``valid`` (bool: the agent's decisions, the samples of the PPO loss), ``forced`` (bool), and
    the scalars ``discrepancy_median`` (ε̄), ``alpha``, ``model_loss`` (L_T of the model that
    made the bonuses, on this rollout, before training on it), ``reward_model_loss`` (L_r,
    likewise), the bonus's size ``bonus_to_td_ratio`` (mean|bonus| / mean|δ|) and
    ``clip_share`` (where ``|ε − ε̄| > |δ|``), ``reward_discrepancy_mean`` and
    ``value_discrepancy_mean``, ``model_train_loss`` (the mean training loss of this rollout's
    update), and
    the wall times ``advantage_time_s`` (value passes, model predictions and the math),
    ``model_train_time_s`` and ``wrapper_time_s`` (all the wrapper's own work in the step that
    ended the rollout: recording, both of the others, and the conversions; the same number as
    :attr:`last_step_wrapper_time_s`).
    ``info["_" + info_key]`` is the per-env mask, all ``True`` on those steps; on the other
    steps the key is absent.

    Episodes: ``terminated`` removes the bootstrap, ``truncated`` keeps it from the true final
    observation (``info["final_obs"]`` under ``SAME_STEP`` autoreset, as a Gymnasium object
    array with its ``_final_obs`` mask or as a dense array such as ale-py's
    ``AtariVectorEnv`` returns); both cut the advantage sum. Under ``NEXT_STEP`` autoreset the
    step after an episode end is the reset, not a transition: it is ``valid = False``, its
    advantage is zero, and it is left out of the median and of model training. A step whose
    ``info["forced_action"]`` is ``True`` for an env (the env ignored the agent's action and
    took one of its own, e.g. FIRE after a lost life) is no decision either: it is ``valid =
    False`` and ``forced = True`` in the result, but its reward and discount are folded into
    the decision before it in the same episode, and the advantage recursion passes through it
    (a semi-MDP step; :mod:`wrappers.pome_math`). ``DISABLED`` autoreset is refused.

    ``target="model_free"`` gives standard GAE (no model is built); ``target="model_based"``
    gives the paper's model-based PPO, GAE over ``δ̃_t = Q_b − V(s_t)``. Quantities a target
    does not define (ε without a model) are NaN.

    A learner that already computes ``V(s_t)`` in its policy forward pass can hand those
    numbers over with :meth:`provide_values` before each ``step()``; the wrapper then skips
    that value pass (the numbers must come from the same ``value_fn``).

    Timing: after every ``step()``, :attr:`last_step_wrapper_time_s` holds the seconds that
    call spent outside the wrapped env's ``step()``: the recording overhead on most steps,
    everything above on the step that ends a rollout. A learner timing its env steps can
    subtract it rather than add up the fields of ``info[info_key]``.

    Attributes of a learner's interest: ``alpha`` and ``model_lr`` (may be changed between
    rollouts), ``dynamics_model``, ``trainer`` (``None`` for ``"model_free"``),
    ``model_optimizer`` (the trainer's, ``None`` without a trainable model), ``model_epochs``,
    ``model_minibatches``, ``model_loss_coef``, ``model_max_grad_norm`` and ``autocast_dtype``
    (all read from and written to the trainer), and ``rollout_step``.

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
        >>> rollout["wrapper_time_s"] == envs.last_step_wrapper_time_s > 0
        True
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
        model_loss_coef: ``c_T``: the model is trained on ``c_T · L_T + L_r``, where ``L_T``
            is the squared error summed over the predicted state (in [0, 1] units) and ``L_r``
            reaches only the reward head (the default models detach its input).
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
        model_compile_mode: ``"none"`` or a ``torch.compile`` mode for the model's minibatch
            loss in training (:class:`~wrappers.model_trainer.DynamicsModelTrainer`).
        clip_bonus: clip ``ε_t − ε̄`` to ``±|δ_t|`` (the paper); ``False``: ``α · (ε_t − ε̄)``,
            an ablation of the clip. An attribute a learner may change between rollouts.
        model_objective: one of :data:`~wrappers.choices.MODEL_OBJECTIVES`: ``"paper"``, or
            ``"reward_driven"``, the model of before the fidelity fix (``c_T·(L_T/cells +
            L_r)``, and the default model's reward head passing its gradient to the hidden
            layer), an ablation, not the paper's.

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
        model_compile_mode: str = "none",
        clip_bonus: bool = True,
        model_objective: str = "paper",
    ) -> None:
        super().__init__(env)
        if not callable(value_fn):
            raise TypeError(f"value_fn must be callable, got {type(value_fn).__name__}")
        _check_choice("target", target, TARGETS)
        if not isinstance(info_key, str) or not info_key:
            raise ValueError("info_key must be a non-empty string")
        self.clip_bonus = _check_bool("clip_bonus", clip_bonus)
        self.model_objective = _check_choice("model_objective", model_objective, MODEL_OBJECTIVES)
        self.value_fn = value_fn
        self.num_steps = _check_positive_int("num_steps", num_steps)
        self.gamma = _check_unit_interval("gamma", gamma)
        self.gae_lambda = _check_unit_interval("gae_lambda", gae_lambda)
        self.target = target
        self.trainer: DynamicsModelTrainer | None = None
        self.model_epochs = model_epochs
        self.model_minibatches = model_minibatches
        self.model_loss_coef = model_loss_coef
        self.model_max_grad_norm = model_max_grad_norm
        self.value_batch_size = _check_positive_int("value_batch_size", value_batch_size)
        self.autocast_dtype = autocast_dtype
        self.info_key = info_key
        self.device = torch.device(device)
        self.alpha = alpha
        self.last_step_wrapper_time_s = 0.0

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

        self._obs_scale = observation_scale(env.single_observation_space)
        self.dynamics_model: nn.Module | None = None
        if target != "model_free":
            if dynamics_model is None:
                with torch.random.fork_rng(devices=[]):
                    if seed is not None:
                        torch.manual_seed(seed)
                    dynamics_model = build_dynamics_model(
                        env.single_observation_space,
                        env.single_action_space,
                        frame_prediction=frame_prediction,
                        detach_reward=model_objective == "paper",
                    )
            elif not isinstance(dynamics_model, nn.Module):
                raise TypeError(
                    "dynamics_model must be a torch.nn.Module, got "
                    f"{type(dynamics_model).__name__}"
                )
            self.dynamics_model = dynamics_model.to(self.device)
            self.trainer = DynamicsModelTrainer(
                self.dynamics_model,
                lr=model_lr,
                epochs=self._model_epochs,
                minibatches=self._model_minibatches,
                loss_coef=self._model_loss_coef,
                max_grad_norm=self._model_max_grad_norm,
                seed=seed,
                autocast_dtype=self._autocast_dtype,
                obs_scale=self._obs_scale,
                objective=model_objective,
                compile_mode=model_compile_mode,
            )
            self._generator = self.trainer.generator
        else:
            # Never drawn from without a model; kept so that checkpoints have one format.
            self._generator = torch.Generator()
            self._generator.manual_seed(
                seed if seed is not None else int(np.random.SeedSequence().entropy % 2**63)
            )
        self._model_lr = float(model_lr)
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

    model_epochs = _TrainerSetting(
        "epochs", lambda v: _check_positive_int("model_epochs", v, minimum=0)
    )
    """Passes over each rollout when training the model (0 freezes it); the trainer's."""
    model_minibatches = _TrainerSetting(
        "minibatches", lambda v: _check_positive_int("model_minibatches", v)
    )
    """Minibatches per pass; the trainer's."""
    model_loss_coef = _TrainerSetting(
        "loss_coef", lambda v: _check_non_negative("model_loss_coef", v)
    )
    """``c_T``; the trainer's."""
    model_max_grad_norm = _TrainerSetting(
        "max_grad_norm", lambda v: _check_grad_norm("model_max_grad_norm", v)
    )
    """The model's gradient-norm clip, or ``None``; the trainer's."""
    autocast_dtype = _TrainerSetting("autocast_dtype", _check_autocast_dtype)
    """The dynamics model's autocast dtype, for its predictions and its training."""

    @property
    def model_lr(self) -> float:
        """The dynamics model's learning rate; setting it updates the trainer's optimizer."""
        return self.trainer.lr if self.trainer is not None else self._model_lr

    @model_lr.setter
    def model_lr(self, value: float) -> None:
        self._model_lr = float(value)
        if self.trainer is not None:
            self.trainer.lr = self._model_lr

    @property
    def model_optimizer(self) -> torch.optim.Optimizer | None:
        """The dynamics model's optimizer (the trainer's); ``None`` without trainable model."""
        return self.trainer.optimizer if self.trainer is not None else None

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

    def continue_from(self, obs: Any) -> None:
        """Starts a new rollout from the observations ``obs`` instead of a reset: for a
        learner that restored the wrapped envs' state itself (a resumed run continuing its
        games in progress). Needs ``SAME_STEP`` autoreset (under ``NEXT_STEP`` the wrapper
        would not know which envs ended an episode on the last step)."""
        if self.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("continue_from needs a SAME_STEP autoreset env")
        self._t = 0
        self._started = True
        self._obs[0] = obs
        self._prev_done[:] = False
        self._provided[:] = False
        self._final_obs.clear()

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Steps the envs; on the last step of a rollout, adds ``info[info_key]``.

        Sets :attr:`last_step_wrapper_time_s` to the seconds spent in this call outside the
        wrapped env's ``step()``.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        env_returned = time.perf_counter()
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
        if FORCED_ACTION_KEY in info:
            self._forced[t] = np.asarray(info[FORCED_ACTION_KEY], dtype=bool)
        else:
            self._forced[t] = False
        self._obs[t + 1] = obs
        self._prev_done[:] = dones
        self._t = t + 1
        result = None
        if self._t == self.num_steps:
            info = dict(info)
            info[self.info_key] = result = self._finish_rollout()
            info["_" + self.info_key] = np.ones(self.num_envs, dtype=bool)
            self._obs[0] = self._obs[self.num_steps]
            self._provided[:] = False
            self._final_obs.clear()
            self._t = 0
        elapsed = time.perf_counter() - env_returned
        self.last_step_wrapper_time_s = elapsed
        if result is not None:
            result["wrapper_time_s"] = elapsed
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
        self._forced = np.zeros((k, n), dtype=bool)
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

    def _values_of(self, obs: torch.Tensor) -> torch.Tensor:
        """``V`` of a batch of observations, in chunks of ``value_batch_size``."""
        return batched_values(self.value_fn, obs, self.value_batch_size, self.device)

    def _rollout(self) -> Rollout:
        """The recorded rollout as tensors on ``device``, with ``V(s_t)`` and ``V(s_{t+1})``.

        ``V`` comes from the provided rows and one batched pass over the rest (``s_k``
        included), and, for truncations, from a pass over their true final observations;
        ``obs``, ``next_obs`` and ``actions`` may share memory with the wrapper's buffers.
        """
        k, n = self.num_steps, self.num_envs
        dev = self.device
        obs = torch.from_numpy(self._obs).to(dev)
        obs_shape = obs.shape[2:]

        # V(s_t) for t = 0..k: the provided rows, and one batched pass over the rest.
        values_all = torch.empty((k + 1, n), device=dev)
        provided = torch.from_numpy(self._provided_values).to(dev)
        missing = [t for t in range(k) if not self._provided[t]] + [k]
        values_all[:k] = provided
        rows = torch.tensor(missing, device=dev)
        values_all[rows] = self._values_of(obs[rows].reshape(-1, *obs_shape)).reshape(-1, n)

        terminated = torch.from_numpy(self._terminated).to(dev)
        truncated = torch.from_numpy(self._truncated).to(dev)

        # The true next state s_{t+1}: the next row, or the final observation of an episode.
        # (compute_pome zeroes V(s_{t+1}) of terminated steps.)
        next_obs = obs[1:]
        next_values = values_all[1:].clone()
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
        return Rollout(
            obs=obs[:k],
            actions=torch.from_numpy(self._actions).to(dev),
            rewards=torch.from_numpy(self._rewards).to(dev),
            next_obs=next_obs,
            terminated=terminated,
            truncated=truncated,
            valid=torch.from_numpy(self._valid).to(dev),
            values=values_all[:k],
            next_values=next_values,
            forced=torch.from_numpy(self._forced).to(dev),
        )

    def _train_model(self, rollout: Rollout) -> float:
        """One update of the dynamics model on the rollout (NaN when there is none)."""
        if self.trainer is None:
            return float("nan")
        return self.trainer.fit(rollout)

    def _finish_rollout(self) -> dict[str, Any]:
        """Record → :class:`Rollout` → :func:`compute_pome` → model update → the info dict."""
        started = time.perf_counter()
        rollout = self._rollout()
        result = compute_pome(
            rollout,
            value_fn=self.value_fn,
            dynamics_model=self.dynamics_model,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            alpha=self.alpha,
            target=self.target,
            value_batch_size=self.value_batch_size,
            autocast_dtype=self.autocast_dtype,
            obs_scale=self._obs_scale,
            clip_bonus=self.clip_bonus,
        )
        train_started = time.perf_counter()
        result.model_train_loss = self._train_model(rollout)
        train_time = time.perf_counter() - train_started
        result.model_train_time_s = train_time
        info = result.as_info()
        info["advantage_time_s"] = time.perf_counter() - started - train_time
        return info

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

