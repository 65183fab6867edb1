"""POME as a Gymnasium vector-env wrapper.

:class:`PomeVectorWrapper` records the transitions that pass through it, and every
``num_steps`` steps it hands the rollout to the core, :func:`wrappers.pome_core.compute_pome`
(the POME advantages; see :mod:`wrappers.pome_math` for the equations), then to
:class:`wrappers.model_trainer.DynamicsModelTrainer` (one update of the dynamics model). The
results arrive in ``info[info_key]``, so any PPO loop can use them in place of its own GAE.
The recording (``reset``, ``step``, ``continue_from``, the provided values) is the base class
:class:`wrappers.recording_wrapper.RecordingVectorWrapper`'s, which it shares with the
intrinsic-bonus wrappers; the model, its settings and the checkpoint are
:class:`wrappers.wrapper_state.WrapperState`'s.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from torch import nn

from wrappers.choices import DEFERRED_MODEL_FITS, MODEL_OBJECTIVES
from wrappers.models import default_dynamics_model, observation_scale
from wrappers.pome_core import TARGETS, ValueFn, batched_values, compute_pome
from wrappers.pome_data import Rollout
from wrappers.recorder import FORCED_ACTION_KEY
from wrappers.recording_wrapper import RecordingVectorWrapper
from wrappers.validation import (
    check_bool,
    check_callable,
    check_choice,
    check_int,
    check_non_empty_str,
    check_unit_interval,
)
from wrappers.wrapper_state import WrapperState

__all__ = ["FORCED_ACTION_KEY", "TARGETS", "PomeVectorWrapper"]

class PomeVectorWrapper(WrapperState, RecordingVectorWrapper):
    """Adds POME's model-based exploration bonus to the advantages of a vector env's rollouts.

    The wrapper watches ``step()`` and records the transitions (a
    :class:`~wrappers.recorder.RolloutRecorder`). Every ``num_steps``-th call (counted from
    ``reset()``) it builds the rollout's :class:`~wrappers.pome_data.Rollout` (``V(s_t)`` from
    :meth:`provide_values` or one batched pass of ``value_fn``) and hands it to
    :func:`~wrappers.pome_core.compute_pome`, which evaluates the dynamics model ``(r̂, T̂)`` on
    the rollout's state-action pairs and computes ``δ_t``, ``ε_t``, the bonus
    ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` and the advantages ``Â_t`` (GAE over ``δ^POME``
    within each episode) and ``returns = Â_t + V(s_t)``. Then it trains the dynamics model on
    the rollout with its :attr:`trainer` (a :class:`~wrappers.model_trainer.DynamicsModelTrainer`;
    so a rollout's bonus comes from the model as it was before it saw that rollout) and
    returns everything in ``info[info_key]``: the dict
    :meth:`~wrappers.pome_data.PomeResult.as_info`, every field of
    :class:`~wrappers.pome_data.PomeResult` (its docstring says what each is), the
    ``(num_steps, num_envs)`` quantities as float32 arrays (``advantages``, ``returns``,
    ``bonuses``, ``discrepancies``, …; ``valid`` and ``forced`` bool) and the scalars
    (``discrepancy_median``, ``model_loss``, …) as floats. ``model_loss`` is ``L_T`` of the
    model that made the bonuses, on this rollout, before training on it;
    ``advantage_time_s`` the value passes, model predictions and math; ``wrapper_time_s``
    all the wrapper's own work in the step that ended the rollout (recording, the advantages,
    the model's training and the conversions; the same number as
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
    (all read from and written to the trainer; these and the checkpoint, :meth:`state_dict`,
    are the base class :class:`~wrappers.wrapper_state.WrapperState`'s), and ``rollout_step``
    (the base class :class:`~wrappers.recording_wrapper.RecordingVectorWrapper`'s, as are
    :meth:`reset`, :meth:`step` and :meth:`continue_from`).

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
            (:func:`wrappers.models.build_dynamics_model`). It may also define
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
            ``"reward_driven"`` (``c_T·(L_T/cells + L_r)``, and the default model's reward
            head passing its gradient to the hidden layer), an ablation, not the paper's.
        model_fit: one of :data:`~wrappers.choices.MODEL_FITS`: ``"inline"`` fits the model
            in the step that ends a rollout; ``"background"`` on a thread of its own
            (:mod:`wrappers.background_fit`), joined at the next rollout's end (its bonuses
            need the fitted model), by :meth:`state_dict`, by :meth:`close` or by
            :meth:`wait_model_fit`: the same numbers, the fit hidden behind the learner's
            update and next rollout where a CPU core is free; ``"process"`` the same in a
            worker process (:mod:`wrappers.process_fit`; the model must pickle, the device
            be the CPU, and a script keep its entry point under ``if __name__ ==
            "__main__":``), for models
            whose fit holds Python's GIL (an MLP's). Until it is joined, the
            rollout's ``info`` holds NaN as ``model_train_loss`` and ``model_train_time_s``;
            the join writes them into that same dict. Read the model from outside only after
            :meth:`wait_model_fit`.

    Raises:
        ValueError: an argument is out of range, the target is unknown, the autoreset mode is
            ``DISABLED``, or the default model cannot handle the spaces.
        TypeError: ``value_fn`` is not callable or ``dynamics_model`` is not a module.
    """

    _disabled_error = (
        "PomeVectorWrapper needs an env that resets itself: autoreset mode DISABLED is not "
        "supported, use SAME_STEP (recommended) or NEXT_STEP"
    )
    _final_obs_use = "is needed to bootstrap truncations and to train the model"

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
        model_fit: str = "inline",
    ) -> None:
        super().__init__(env)
        self.value_fn = check_callable("value_fn", value_fn)
        check_choice("target", target, TARGETS)
        self.info_key = check_non_empty_str("info_key", info_key)
        self.clip_bonus = check_bool("clip_bonus", clip_bonus)
        self.model_objective = check_choice("model_objective", model_objective, MODEL_OBJECTIVES)
        self.num_steps = check_int("num_steps", num_steps)
        self.gamma = check_unit_interval("gamma", gamma)
        self.gae_lambda = check_unit_interval("gae_lambda", gae_lambda)
        self.target = target
        self.value_batch_size = check_int("value_batch_size", value_batch_size)
        self.device = torch.device(device)
        if model_fit == "process" and self.device.type != "cpu":
            raise ValueError(
                f"model_fit='process' trains the model in a worker process on the CPU, and the "
                f"wrapper's device is {self.device.type}: use 'inline' or 'background'"
            )
        self._init_settings(
            alpha=alpha, model_epochs=model_epochs, model_minibatches=model_minibatches,
            model_loss_coef=model_loss_coef, model_max_grad_norm=model_max_grad_norm,
            autocast_dtype=autocast_dtype, model_fit=model_fit,
        )
        self.last_fit_wait_s = 0.0
        self._init_autoreset_mode(env, autoreset_mode)

        self._obs_scale = observation_scale(env.single_observation_space)
        if target != "model_free" and dynamics_model is None:
            dynamics_model = default_dynamics_model(
                env.single_observation_space, env.single_action_space, seed=seed,
                frame_prediction=frame_prediction, objective=model_objective,
            )
        self._init_model(
            None if target == "model_free" else dynamics_model, model_lr=model_lr, seed=seed,
            obs_scale=self._obs_scale, objective=model_objective, compile_mode=model_compile_mode,
        )
        self._allocate()

    def provide_values(self, values: np.ndarray | torch.Tensor) -> None:
        """Hands over ``V(s_t)`` of the current observations, shape ``(num_envs,)``.

        Call it before the ``step()`` that acts from these observations. The wrapper then uses
        these numbers instead of evaluating ``value_fn`` on them again.
        """
        self._provide_values(values)

    # ------------------------------------------------------------------------ internals
    def _values_of(self, obs: torch.Tensor) -> torch.Tensor:
        """``V`` of a batch of observations, in chunks of ``value_batch_size``."""
        return batched_values(self.value_fn, obs, self.value_batch_size, self.device)

    def _rollout(self) -> Rollout:
        """The recorded rollout on ``device``: ``V`` from the provided rows and one batched
        pass over the rest (``s_k`` included), and one over the truncations' final
        observations."""
        dev = self.device

        def values(obs: torch.Tensor) -> torch.Tensor:
            return self._recorded_values(self.value_fn, obs)

        def final_values(finals: np.ndarray) -> torch.Tensor:
            return self._values_of(torch.from_numpy(finals).to(dev))

        return self._recorder.rollout(dev, values=values, final_values=final_values)

    def _finish_rollout(self, info: Mapping[str, Any]) -> dict[str, Any]:
        """Record → :class:`Rollout` → :func:`compute_pome` → model update → the info dict.

        ``model_fit="background"`` or ``"process"``: the previous rollout's fit is joined first
        (the bonuses need the model it left), and this rollout's fit is started on its thread
        or in its process."""
        joined = time.perf_counter()
        self.wait_model_fit()
        started = time.perf_counter()
        self.last_fit_wait_s = started - joined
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
        if self.model_fit in DEFERRED_MODEL_FITS:
            out = result.as_info()
            out["advantage_time_s"] = time.perf_counter() - started
            self._train_model_in_background(rollout, out)
            return out
        train_started = time.perf_counter()
        result.model_train_loss = self._train_model(rollout)
        train_time = time.perf_counter() - train_started
        result.model_train_time_s = train_time
        out = result.as_info()
        out["advantage_time_s"] = time.perf_counter() - started - train_time
        return out

    def close(self, **kwargs: Any) -> None:
        """Joins the model's fit in flight, stops its thread or process and closes the envs."""
        try:
            self.close_model_fit()
        finally:
            super().close(**kwargs)
