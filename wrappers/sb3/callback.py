"""The SB3 callback: POME's advantages written into an unmodified SB3 PPO's rollout buffer."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from wrappers.background_fit import ModelFit
from wrappers.choices import MODEL_OBJECTIVES
from wrappers.deferred_fit import DeferredFit
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.models import default_dynamics_model, observation_scale
from wrappers.pome_core import TARGETS, compute_pome
from wrappers.pome_data import PomeResult, Rollout
from wrappers.recorder import RolloutRecorder
from wrappers.sb3 import support
from wrappers.validation import (
    check_bool,
    check_choice,
    check_choice_or_callable,
    check_int,
    check_module,
    check_non_negative,
    check_schedule,
)

__all__ = ["ALPHA_SCHEDULES", "TARGETS", "PomeCallback"]

ALPHA_SCHEDULES = ("constant", "linear")
"""``α`` held, or annealed as ``α · progress_remaining`` (1 at the start of ``learn``, 0 at its
end), or any callable ``progress_remaining -> α``."""

STATE_FORMAT = "pome-sb3-callback"
STATE_VERSION = 1

Schedule = Callable[[float], float]


class PomeCallback(BaseCallback):
    """Replaces the advantages and returns of SB3's rollout buffer with POME's.

    Per rollout of ``k = n_steps`` steps of ``n = n_envs`` envs, with ``V`` the policy's value
    head (``policy.predict_values``, under ``no_grad``, on observations as SB3 preprocesses
    them) and ``(r̂, T̂)`` the dynamics model:

    * ``Q_f = r_t + γ(1 − terminated_t) V(s_{t+1})``, ``δ_t = Q_f − V(s_t)`` with the raw
      reward and the true ``s_{t+1}`` (the final observation at an episode's end);
    * ``Q_b = r̂(s_t, a_t) + γ(1 − terminated_t) V(T̂(s_t, a_t))``, ``ε_t = |Q_b − Q_f|``,
      ``ε̄`` its median over the rollout;
    * ``δ^POME_t = δ_t + α·clip(ε_t − ε̄, −|δ_t|, |δ_t|)``, ``Â_t`` = GAE(γ, λ) over
      ``δ^POME`` within each episode, ``returns = Â_t + V(s_t)``.

    ``γ`` and ``λ`` are the algorithm's (``model.gamma``, ``model.gae_lambda``). A terminated
    step has no bootstrap; a truncated one bootstraps from ``V(final observation)``, as SB3
    does; both end the advantage sum. With ``target="model_free"`` the callback reproduces
    SB3's own advantages and returns (to float32 rounding) and builds no model.

    After the advantages are written, the dynamics model is trained on the rollout
    (:class:`wrappers.DynamicsModelTrainer`, Adam on ``c_T·L_T + L_r``), so each rollout's
    bonus comes from the model as it was before it saw that rollout. With ``model_fit``
    ``"background"`` (a thread) or ``"process"`` (a worker process) that fit runs beside SB3's
    ``train()`` and the next rollout and is joined at the next rollout's end, before its
    bonuses, at the end of ``learn`` and by :meth:`state_dict`: the same numbers.

    What ``V``, ``T̂`` and ``r̂`` see is what SB3's learner sees: the observations SB3 stores in
    its buffer (``s_t``), ``new_obs`` and ``infos[i]["terminal_observation"]`` (``s_{t+1}``),
    the rewards the env returns (before SB3 folds ``γ·V(final obs)`` into truncated ones), and
    for ``Box`` actions the executed action, ``clipped_actions`` (clipped to the action space,
    or unscaled from ``[-1, 1]`` for a ``squash_output`` policy), not the unclipped sample SB3
    stores in its buffer. Under ``VecNormalize(norm_obs=True, norm_reward=True)`` these are
    the normalised observations (the terminal observation too: VecNormalize normalises it)
    and the normalised rewards, and the model learns and predicts in that normalised space.

    VecNormalize (in training mode) updates its running statistics at every step, so they
    move during a rollout, and each observation is normalised with the statistics of the
    step that produced it (each reward with the return std of its step). The callback uses
    exactly what SB3 stored, so that ``target="model_free"`` equals SB3's GAE: ``V``, ``T̂``
    and ``r̂`` see each step's observation as SB3 normalised it at that step, and within one
    rollout the normalisation drifts slightly, as it does for SB3's own learner. ``s_t`` and
    ``s_{t+1}`` were normalised with statistics one update apart, so ``T̂``'s error on a
    transition (and ``ε_t``) can include that normalisation change, and a model trained on
    one rollout meets the next in slightly moved units. On HalfCheetah-v4 (PPO's defaults,
    2048-step rollouts) the change between consecutive steps was at most 0.012 σ per
    dimension from the second rollout on (0.003 σ after the tenth), against a mean
    ``‖s_{t+1} − s_t‖²`` of about 25; over a whole rollout the mean moved up to 0.95 σ in
    the second rollout and up to 0.07 σ after the tenth. The first rollout starts from
    VecNormalize's initial statistics and drifts far more. The drift is logged every rollout
    (below); ``VecNormalize.training = False`` freezes it, for SB3's learner too.

    Logged to SB3's logger each rollout: ``pome/<name>`` for each of
    :meth:`~wrappers.pome_data.PomeResult.diagnostics` (``bonus_mean``, ``bonus_abs_mean``,
    ``discrepancy_median``, ``alpha``, ``model_loss``: ``L_T`` of the model that made the
    bonuses, on this rollout, ``reward_model_loss``, ``model_train_loss``,
    ``bonus_to_td_ratio``, ``clip_share``, ``reward_discrepancy``, ``value_discrepancy``;
    NaN where the target does not define them). Under ``VecNormalize(norm_obs=True)`` also
    the drift of its observation statistics over the rollout, ``μ, σ²`` at its start against
    its end, in units of the starting ``σ = sqrt(σ² + ε)``: ``pome/obs_norm_mean_shift``
    (``max_d |μ_end − μ_start| / σ_start``) and ``pome/obs_norm_std_change``
    (``max_d |σ_end / σ_start − 1|``); not logged without it.

    Args:
        alpha: the bonus coefficient ``α >= 0``.
        target: one of :data:`TARGETS`.
        alpha_schedule: ``"constant"``, ``"linear"`` (``α · progress_remaining``; like SB3's
            linear learning rate it reaches 0 on the last rollout) or a callable
            ``progress_remaining -> α``.
        dynamics_model: a module with ``forward(obs_float, actions) -> (next_obs_pred,
            reward_pred)`` in observation units and layout (SB3's: channels first for
            images), or ``None`` for :func:`wrappers.build_dynamics_model` of the env's spaces.
        model_lr: the model's Adam learning rate: ``None`` follows the algorithm's own
            learning-rate schedule, a float holds, a callable maps ``progress_remaining``.
        model_epochs: passes over each rollout when training the model; 0 freezes it.
        model_minibatches: minibatches per pass.
        model_loss_coef: ``c_T`` in ``c_T·L_T + L_r``.
        clip_bonus: clip ``ε_t − ε̄`` to ``±|δ_t|`` (the paper); ``False`` is an ablation.
        model_objective: one of :data:`~wrappers.choices.MODEL_OBJECTIVES`: ``"paper"``, or
            ``"reward_driven"`` (an ablation, not the paper's; the default model's reward head
            then passes its gradient to the hidden layer).
        seed: seeds the default model's initial weights and the model's minibatch shuffling;
            ``None`` takes the algorithm's ``seed``.
        model_fit: one of :data:`~wrappers.choices.MODEL_FITS`: ``"inline"`` trains the
            model at the rollout's end; ``"background"`` on a thread of its own (pays for the
            convolutional models, whose kernels release Python's GIL, with a CPU core free);
            ``"process"`` in a worker process (pays for the MLP models with a core free; CPU
            only; the model must pickle). A deferred fit logs ``pome/model_train_loss`` of the
            *previous* rollout's fit (joined at this rollout's end; NaN at the first).
        verbose: SB3's verbosity; 1 prints one line when training starts.

    ``progress_remaining`` is ``1 − num_timesteps / total_timesteps`` at the end of the
    rollout: the value SB3's ``train()`` uses for the policy's learning rate of the update
    that follows.

    Attributes:
        last_result: the :class:`wrappers.PomeResult` of the latest rollout (or ``None``).
        last_rollout: the :class:`wrappers.Rollout` it was computed from: raw rewards, true
            next observations, terminated and truncated (or ``None``).
        rollouts: how many rollouts this callback has rewritten.
        last_obs_norm_drift: ``{"mean_shift": ..., "std_change": ...}`` of the latest rollout
            (as logged), or ``None`` without ``VecNormalize(norm_obs=True)``.
        dynamics_model: the dynamics model (``None`` before ``learn`` and for
            ``"model_free"``).

    Raises (at construction): ``ValueError``/``TypeError`` for arguments out of range. Raises
    (when ``learn`` starts): ``TypeError``/``ValueError`` for an algorithm, policy, env or
    space it does not support (see the package's docstring).
    """

    def __init__(
        self,
        alpha: float = 0.1,
        target: str = "pome",
        alpha_schedule: str | Schedule = "constant",
        dynamics_model: nn.Module | None = None,
        model_lr: float | Schedule | None = None,
        model_epochs: int = 4,
        model_minibatches: int = 4,
        model_loss_coef: float = 2.0,
        clip_bonus: bool = True,
        model_objective: str = "paper",
        seed: int | None = None,
        model_fit: str = "inline",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        self.target = check_choice("target", target, TARGETS)
        self.alpha = check_non_negative("alpha", alpha)
        self.alpha_schedule = check_choice_or_callable(
            "alpha_schedule", alpha_schedule, ALPHA_SCHEDULES, "progress_remaining -> alpha"
        )
        if dynamics_model is not None:
            check_module("dynamics_model", dynamics_model)
        self.model_lr = check_schedule("model_lr", model_lr)
        self.model_epochs = check_int("model_epochs", model_epochs, minimum=0)
        self.model_minibatches = check_int("model_minibatches", model_minibatches)
        self.model_loss_coef = check_non_negative("model_loss_coef", model_loss_coef)
        self.clip_bonus = check_bool("clip_bonus", clip_bonus)
        self.model_objective = check_choice("model_objective", model_objective, MODEL_OBJECTIVES)
        self.seed = seed
        self._fits = DeferredFit(model_fit)
        self.model_fit = self._fits.mode
        self.dynamics_model: nn.Module | None = dynamics_model
        self.trainer: DynamicsModelTrainer | None = None
        self.last_result: PomeResult | None = None
        self.last_rollout: Rollout | None = None
        self.rollouts = 0
        self.last_obs_norm_drift: dict[str, float] | None = None
        self._vec_normalize: VecNormalize | None = None
        self._obs_stats_start: tuple[np.ndarray, np.ndarray] | None = None
        self._pending_trainer: dict[str, Any] | None = None
        self._spaces: tuple[spaces.Space, spaces.Space] | None = None
        self._recorder: RolloutRecorder | None = None

    # ----------------------------------------------------------------- SB3 callback hooks
    def _init_callback(self) -> None:
        """Checks the algorithm, policy, env and spaces; builds the model on the first call."""
        algo = self.model
        support.check_supported(algo)
        if self.model_fit == "process" and algo.device.type != "cpu":
            raise ValueError(
                f"PomeCallback(model_fit='process') trains the model in a worker process on the "
                f"CPU, and this algorithm runs on {algo.device.type}: use 'inline' or 'background'"
            )
        obs_space, action_space = algo.observation_space, algo.action_space
        self._vec_normalize = support.obs_normalizer(algo)
        if self._spaces is not None and self._spaces != (obs_space, action_space):
            raise ValueError(
                "this PomeCallback's dynamics model was built for other spaces "
                f"({self._spaces[0]}, {self._spaces[1]}); use a new callback"
            )
        self._spaces = (obs_space, action_space)
        if self.target != "model_free" and self.trainer is None:
            self._build_model(obs_space, action_space)
        if self.trainer is not None:
            self.trainer.model.to(algo.device)
        if self.verbose >= 1:
            print(
                f"PomeCallback: target={self.target} alpha={self.alpha} "
                f"schedule={self.alpha_schedule} model={type(self.dynamics_model).__name__}"
            )

    def _on_rollout_start(self) -> None:
        algo = self.model
        space = algo.observation_space
        self._recorder = RolloutRecorder(algo.n_steps, algo.n_envs, space.shape, space.dtype)
        self._recorder.start(algo._last_obs)
        self._obs_stats_start = support.obs_stats(self._vec_normalize)

    def _on_step(self) -> bool:
        """Records step ``t``: called after ``env.step``, before SB3 bootstraps truncations
        into ``rewards`` (in place) and before ``rollout_buffer.add``."""
        assert self._recorder is not None
        self._recorder.record(**support.step_record(self.locals))
        return True

    def _on_rollout_end(self) -> None:
        """Writes POME's advantages and returns into the buffer, then trains the model."""
        algo = self.model
        buffer = algo.rollout_buffer
        recorder = self._recorder
        assert recorder is not None
        if not recorder.full:
            raise RuntimeError(
                f"PomeCallback recorded {recorder.t} of the rollout's {recorder.num_steps} steps"
            )
        previous_fit = self.wait_model_fit()  # this rollout's bonuses need the fitted model
        rollout = support.buffer_rollout(recorder, buffer, self.locals, algo.policy)
        progress = support.progress_remaining(algo)
        result = compute_pome(
            rollout,
            value_fn=lambda obs: support.tensor_values(algo.policy, obs),
            dynamics_model=self.dynamics_model,
            gamma=float(algo.gamma),
            gae_lambda=float(algo.gae_lambda),
            alpha=support.scheduled(self.alpha_schedule, progress, self.alpha),
            target=self.target,
            obs_scale=observation_scale(algo.observation_space),
            clip_bonus=self.clip_bonus,
        )
        advantages = result.advantages.detach().to("cpu", torch.float32).numpy()
        buffer.advantages = advantages.reshape(buffer.advantages.shape).copy()
        buffer.returns = (buffer.advantages + buffer.values).astype(np.float32)
        self.last_result, self.last_rollout = result, rollout
        self.last_obs_norm_drift = support.obs_norm_drift(
            self._obs_stats_start, support.obs_stats(self._vec_normalize)
        )
        self.rollouts += 1

        if self.trainer is not None:
            self.trainer.lr = self._model_lr_at(progress)
            if self.model_fit == "inline":
                started = time.perf_counter()
                result.model_train_loss = float(self.trainer.fit(rollout))
                result.model_train_time_s = time.perf_counter() - started
            else:
                self._fits.start(self.trainer, rollout, {})  # on a copy of the rollout
        self._log(result, previous_fit)
        self._recorder = None

    def _on_training_end(self) -> None:
        """Joins the fit in flight and stops its thread or process (``learn`` starts them
        again)."""
        self.close_model_fit()

    # ------------------------------------------------------------------ the deferred fit
    def wait_model_fit(self) -> ModelFit | None:
        """Waits for the model's fit in flight (``model_fit`` ``"background"`` or
        ``"process"``) and returns its loss and seconds; ``None`` when none is in flight. Call
        it before reading the model or its optimizer from outside during ``learn``.
        Interrupted while it waits, the fit stays in flight, and the next call waits for it."""
        return self._fits.join()

    def close_model_fit(self) -> None:
        """Joins the fit in flight and stops its thread or process."""
        self._fits.close()

    # -------------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The callback's state as plain data (loadable with ``torch.load(weights_only=True)``):
        the dynamics model, its optimizer, learning rate and shuffling generator
        (:meth:`wrappers.DynamicsModelTrainer.state_dict`), the number of rollouts seen, and
        for reference the target and ``α`` (after the fit in flight)."""
        self.wait_model_fit()
        trainer = self.trainer.state_dict() if self.trainer is not None else self._pending_trainer
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "target": self.target,
            "alpha": self.alpha,
            "rollouts": self.rollouts,
            "trainer": trainer,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`state_dict` saved: the dynamics model and its training state,
        and the rollout count. ``α`` and the schedules stay this callback's own arguments.

        Before ``learn`` builds the model the state is kept, and applied when it is built.

        Raises:
            ValueError: not a state of this class and version, or of another target.
        """
        self.wait_model_fit()
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise ValueError("not a PomeCallback state (no 'format': 'pome-sb3-callback')")
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported PomeCallback state version {state.get('version')!r}")
        if (state["target"] == "model_free") != (self.target == "model_free"):
            raise ValueError(
                f"the state is of a target={state['target']!r} callback, this one is "
                f"target={self.target!r}: one has a dynamics model, the other not"
            )
        trainer = state["trainer"]
        if self.trainer is not None and trainer is not None:
            self.trainer.load_state_dict(trainer)
            self._pending_trainer = None
        else:
            self._pending_trainer = trainer
        self.rollouts = int(state["rollouts"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes :meth:`state_dict` with ``torch.save`` (save it beside ``model.save()``)."""
        torch.save(self.state_dict(), path)

    def load(self, path: str | os.PathLike[str]) -> PomeCallback:
        """Reads a :meth:`save` file with ``torch.load(weights_only=True)``; returns ``self``."""
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        return self

    # ------------------------------------------------------------------------ internals
    def _build_model(self, obs_space: spaces.Space, action_space: spaces.Space) -> None:
        seed = self.seed if self.seed is not None else getattr(self.model, "seed", None)
        model = self.dynamics_model
        if model is None:
            try:
                model = default_dynamics_model(
                    obs_space, action_space, seed=seed, objective=self.model_objective
                )
            except ValueError as exc:
                raise ValueError(f"PomeCallback: {exc}") from None
        self.dynamics_model = model.to(self.model.device)
        initial_lr = self._model_lr_at(1.0)
        self.trainer = DynamicsModelTrainer(
            self.dynamics_model,
            lr=initial_lr,
            epochs=self.model_epochs,
            minibatches=self.model_minibatches,
            loss_coef=self.model_loss_coef,
            seed=seed,
            obs_scale=observation_scale(obs_space),
            objective=self.model_objective,
        )
        if self._pending_trainer is not None:
            self.trainer.load_state_dict(self._pending_trainer)
            self._pending_trainer = None

    def _model_lr_at(self, progress: float) -> float:
        schedule = self.model.lr_schedule if self.model_lr is None else self.model_lr
        return support.scheduled(schedule, progress)

    def _log(self, result: PomeResult, previous_fit: ModelFit | None) -> None:
        record = self.logger.record
        for name, value in result.diagnostics().items():
            record(f"pome/{name}", value)
        if self.model_fit != "inline":  # the previous rollout's fit, joined at this one's end
            record("pome/model_train_loss",
                   float("nan") if previous_fit is None else previous_fit.loss)
        drift = self.last_obs_norm_drift
        if drift is not None:  # VecNormalize(norm_obs=True) only
            record("pome/obs_norm_mean_shift", drift["mean_shift"])
            record("pome/obs_norm_std_change", drift["std_change"])
