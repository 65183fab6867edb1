"""POME for Stable-Baselines3: a callback that gives an unmodified SB3 PPO POME's advantages.

:class:`PomeCallback` is a ``stable_baselines3.common.callbacks.BaseCallback``. While SB3
collects a rollout it records what SB3's ``RolloutBuffer`` does not keep: the raw rewards
(SB3 folds ``γ·V(final obs)`` into the reward of a truncated step), the true next
observations (``infos[i]["terminal_observation"]`` at episode ends), and which episode ends
were terminations and which truncations (``infos[i]["TimeLimit.truncated"]``). When the
rollout is complete, after SB3 has computed its own GAE, the callback computes POME's
advantages with :func:`wrappers.compute_pome` (the bonus comes from the dynamics model as it
was before this rollout), writes them over ``rollout_buffer.advantages`` and
``rollout_buffer.returns`` (``returns = advantages + the buffer's values``), and then trains
the dynamics model on the rollout. PPO's ``train()`` then uses them as it would its own.

Usage (a short run; any PPO or A2C with an ``MlpPolicy`` or ``CnnPolicy`` works the same):

    >>> from stable_baselines3 import PPO
    >>> from wrappers.sb3 import PomeCallback
    >>> model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=1)
    >>> pome = PomeCallback(alpha=0.1, seed=1)
    >>> model = model.learn(128, callback=pome)
    >>> pome.last_result.advantages.shape, pome.rollouts
    (torch.Size([64, 1]), 2)

A full run, its dynamics model saved beside the SB3 model and resumed:

    >>> model = PPO("MlpPolicy", "CartPole-v1", seed=1)  # doctest: +SKIP
    >>> model.learn(100_000, callback=pome := PomeCallback(alpha=0.1))  # doctest: +SKIP
    >>> model.save("ppo_cartpole"); pome.save("ppo_cartpole.pome.pt")  # doctest: +SKIP
    >>> model = PPO.load("ppo_cartpole", env=model.get_env())  # doctest: +SKIP
    >>> pome = PomeCallback(alpha=0.1).load("ppo_cartpole.pome.pt")  # doctest: +SKIP
    >>> model.learn(50_000, callback=pome, reset_num_timesteps=False)  # doctest: +SKIP

Supported: SB3's on-policy algorithms that use ``OnPolicyAlgorithm.collect_rollouts`` and a
plain ``RolloutBuffer`` (``PPO`` and ``A2C``), with ``Box`` observations (vectors, or image
stacks such as ``VecFrameStack`` + ``VecTransposeImage`` Atari frames) and any action space
the dynamics model handles (the default models: ``Discrete`` actions, or 1-d ``Box`` actions
with vector observations, e.g. ``PPO("MlpPolicy", "HalfCheetah-v4")``), with or without
``VecNormalize(norm_obs=..., norm_reward=...)`` (rl-zoo3's MuJoCo setting; see
:class:`PomeCallback` for what the model then sees). Refused with one
``TypeError``/``ValueError`` when ``learn`` starts: off-policy algorithms (DQN, SAC, TD3, ...),
recurrent policies and algorithms with their own rollout loop or buffer (sb3-contrib's
``RecurrentPPO``, ``MaskablePPO``), ``Dict`` or other non-``Box`` observations, and spaces the
default dynamics model cannot handle (pass ``dynamics_model=`` then; for instance image
frames under ``VecNormalize(norm_obs=True)``, which SB3 turns into ``float32`` frames).

Needs ``stable-baselines3`` (``pip install -e ".[sb3]"``); ``import wrappers`` does not.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from wrappers.choices import MODEL_OBJECTIVES
from wrappers.dynamics_models import build_dynamics_model, observation_scale
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.pome_core import (
    TARGETS,
    PomeResult,
    Rollout,
    _check_bool,
    _check_choice,
    compute_pome,
)
from wrappers.pome_wrapper import FORCED_ACTION_KEY

_EXTRA_HINT = (
    'wrappers.sb3 needs stable-baselines3: pip install -e ".[sb3]" (in the pome checkout)'
)

try:
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
    from stable_baselines3.common.vec_env import (
        VecEnv,
        VecFrameStack,
        VecNormalize,
        VecTransposeImage,
        unwrap_vec_normalize,
    )
except ImportError as exc:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(f"{_EXTRA_HINT} ({exc})") from None

__all__ = ["ALPHA_SCHEDULES", "TARGETS", "PomeCallback", "make_atari_vec_env"]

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
    bonus comes from the model as it was before it saw that rollout.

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

    Logged to SB3's logger each rollout: ``pome/bonus_mean``, ``pome/bonus_abs_mean``,
    ``pome/discrepancy_median``, ``pome/alpha``, ``pome/model_loss`` (``L_T`` of the model
    that made the bonuses, on this rollout), ``pome/reward_model_loss`` (``L_r``, likewise),
    ``pome/model_train_loss`` (the mean loss of this rollout's model update), the bonus's size
    ``pome/bonus_to_td_ratio`` (``mean|bonus| / mean|δ|``) and ``pome/clip_share`` (where
    ``|ε − ε̄| > |δ|``), and ε's parts ``pome/reward_discrepancy`` (``mean|r̂ − r|``) and
    ``pome/value_discrepancy`` (``mean γ|V(T̂) − V(s')|``). Quantities
    a target does not define are NaN. Under ``VecNormalize(norm_obs=True)`` also the drift of
    its observation statistics over the rollout, ``μ, σ²`` at its start against its end, in
    units of the starting ``σ = sqrt(σ² + ε)``: ``pome/obs_norm_mean_shift``
    (``max_d |μ_end − μ_start| / σ_start``) and ``pome/obs_norm_std_change``
    (``max_d |σ_end / σ_start − 1|``); NaN without it.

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
            ``"reward_driven"`` (the model of before the fidelity fix; the default model's
            reward head then passes its gradient to the hidden layer).
        seed: seeds the default model's initial weights and the model's minibatch shuffling;
            ``None`` takes the algorithm's ``seed``.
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
    space it does not support (see the module's docstring).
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
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        _check_choice("target", target, TARGETS)
        alpha = float(alpha)
        if not math.isfinite(alpha) or alpha < 0:
            raise ValueError(f"alpha must be a finite number >= 0, got {alpha}")
        if not callable(alpha_schedule) and alpha_schedule not in ALPHA_SCHEDULES:
            raise ValueError(
                f"unknown alpha_schedule {alpha_schedule!r}; expected 'constant', 'linear' or a "
                "callable progress_remaining -> alpha"
            )
        if dynamics_model is not None and not isinstance(dynamics_model, nn.Module):
            raise TypeError(
                f"dynamics_model must be a torch.nn.Module, got {type(dynamics_model).__name__}"
            )
        if isinstance(model_lr, bool) or not (
            model_lr is None or callable(model_lr) or isinstance(model_lr, (int, float))
        ):
            raise TypeError(f"model_lr must be None, a float or a callable, got {model_lr!r}")
        if isinstance(model_lr, (int, float)) and not (math.isfinite(model_lr) and model_lr > 0):
            raise ValueError(f"model_lr must be > 0, got {model_lr}")
        for name, value, minimum in (
            ("model_epochs", model_epochs, 0),
            ("model_minibatches", model_minibatches, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name} must be an int, got {type(value).__name__}")
            if value < minimum:
                raise ValueError(f"{name} must be >= {minimum}, got {value}")
        model_loss_coef = float(model_loss_coef)
        if not math.isfinite(model_loss_coef) or model_loss_coef < 0:
            raise ValueError(f"model_loss_coef must be >= 0, got {model_loss_coef}")
        self.clip_bonus = _check_bool("clip_bonus", clip_bonus)
        self.model_objective = _check_choice("model_objective", model_objective, MODEL_OBJECTIVES)
        self.alpha = alpha
        self.target = target
        self.alpha_schedule = alpha_schedule
        self.model_lr = model_lr
        self.model_epochs = int(model_epochs)
        self.model_minibatches = int(model_minibatches)
        self.model_loss_coef = model_loss_coef
        self.seed = seed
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
        self._t = 0

    # ----------------------------------------------------------------- SB3 callback hooks
    def _init_callback(self) -> None:
        """Checks the algorithm, policy, env and spaces; builds the model on the first call."""
        algo = self.model
        name = type(algo).__name__
        if isinstance(algo, OffPolicyAlgorithm):
            raise TypeError(
                f"PomeCallback needs an on-policy algorithm (PPO or A2C); {name} is off-policy "
                "and has no rollout advantages to replace"
            )
        if not isinstance(algo, OnPolicyAlgorithm):
            raise TypeError(f"PomeCallback needs an on-policy SB3 algorithm (PPO, A2C), got {name}")
        if type(algo).collect_rollouts is not OnPolicyAlgorithm.collect_rollouts:
            raise TypeError(
                f"PomeCallback supports SB3's own OnPolicyAlgorithm.collect_rollouts; {name} "
                "overrides it (recurrent or masked PPO from sb3-contrib are not supported)"
            )
        policy = algo.policy
        if any(hasattr(policy, attr) for attr in ("lstm_actor", "lstm_critic", "lstm")):
            raise TypeError(f"PomeCallback does not support recurrent policies ({name})")
        buffer = getattr(algo, "rollout_buffer", None)
        if type(buffer) is not RolloutBuffer:
            raise TypeError(
                "PomeCallback needs SB3's plain RolloutBuffer, got "
                f"{type(buffer).__name__} (Dict observations and custom buffers are not "
                "supported)"
            )
        if not hasattr(policy, "predict_values"):
            raise TypeError(f"the policy {type(policy).__name__} has no predict_values")
        obs_space, action_space = algo.observation_space, algo.action_space
        if not isinstance(obs_space, spaces.Box):
            raise TypeError(
                f"PomeCallback needs a Box observation space, got {type(obs_space).__name__}"
            )
        env = algo.get_env()
        normalize = None if env is None else unwrap_vec_normalize(env)
        # VecNormalize(norm_obs=True): the callback records what SB3 stores (normalised obs,
        # rewards as the env returns them), and only reads the statistics to log their drift.
        self._vec_normalize = normalize if normalize is not None and normalize.norm_obs else None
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
        k, n = algo.n_steps, algo.n_envs
        self._obs = np.zeros((k + 1, n, *space.shape), dtype=space.dtype)
        self._obs[0] = algo._last_obs
        self._actions: np.ndarray | None = None
        self._rewards = np.zeros((k, n), dtype=np.float32)
        self._terminated = np.zeros((k, n), dtype=bool)
        self._truncated = np.zeros((k, n), dtype=bool)
        self._forced = np.zeros((k, n), dtype=bool)
        self._final_obs: dict[tuple[int, int], np.ndarray] = {}
        self._t = 0
        self._obs_stats_start = self._obs_stats()

    def _on_step(self) -> bool:
        """Records step ``t``: called after ``env.step``, before SB3 bootstraps truncations
        into ``rewards`` (in place) and before ``rollout_buffer.add``."""
        loc = self.locals
        t = self._t
        k = self._rewards.shape[0]
        if t >= k:
            raise RuntimeError(f"PomeCallback saw more than n_steps={k} steps in one rollout")
        actions = np.asarray(loc.get("clipped_actions", loc["actions"]))
        if self._actions is None:
            self._actions = np.zeros((k, *actions.shape), dtype=actions.dtype)
        self._actions[t] = actions
        self._rewards[t] = np.asarray(loc["rewards"], dtype=np.float32)  # a copy: raw rewards
        self._obs[t + 1] = loc["new_obs"]
        # A step an env forced (its info's ``forced_action``) is folded into the decision
        # before it; SB3's loss has no mask, so its slot keeps advantage 0 and return V(s).
        for i, info in enumerate(loc.get("infos") or ()):
            self._forced[t, i] = bool(info.get(FORCED_ACTION_KEY, False))
        dones = np.asarray(loc["dones"], dtype=bool)
        if dones.any():
            infos = loc["infos"]
            for i in np.flatnonzero(dones):
                info = infos[i]
                final = info.get("terminal_observation")
                if final is None:
                    raise RuntimeError(
                        f"env {i} ended an episode without info['terminal_observation']; "
                        "PomeCallback needs SB3's VecEnv conventions"
                    )
                if info.get("TimeLimit.truncated", False):
                    self._truncated[t, i] = True
                else:
                    self._terminated[t, i] = True
                self._final_obs[(t, int(i))] = np.array(final, dtype=self._obs.dtype, copy=True)
        self._t = t + 1
        return True

    def _on_rollout_end(self) -> None:
        """Writes POME's advantages and returns into the buffer, then trains the model."""
        algo = self.model
        buffer = algo.rollout_buffer
        k = self._rewards.shape[0]
        if self._t != k:
            raise RuntimeError(f"PomeCallback recorded {self._t} of the rollout's {k} steps")
        rollout = self._rollout(buffer)
        progress = self._progress_remaining()
        alpha = self._alpha_at(progress)
        result = compute_pome(
            rollout,
            value_fn=self._values,
            dynamics_model=self.dynamics_model,
            gamma=float(algo.gamma),
            gae_lambda=float(algo.gae_lambda),
            alpha=alpha,
            target=self.target,
            obs_scale=observation_scale(algo.observation_space),
            clip_bonus=self.clip_bonus,
        )
        advantages = result.advantages.detach().to("cpu", torch.float32).numpy()
        buffer.advantages = advantages.reshape(buffer.advantages.shape).copy()
        buffer.returns = (buffer.advantages + buffer.values).astype(np.float32)
        self.last_result, self.last_rollout = result, rollout
        self.last_obs_norm_drift = self._obs_norm_drift()
        self.rollouts += 1

        if self.trainer is not None:
            started = time.perf_counter()
            self.trainer.lr = self._model_lr_at(progress)
            result.model_train_loss = float(self.trainer.fit(rollout))
            result.model_train_time_s = time.perf_counter() - started
        self._log(result)
        del self._obs, self._final_obs

    # -------------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The callback's state as plain data (loadable with ``torch.load(weights_only=True)``):
        the dynamics model, its optimizer, learning rate and shuffling generator
        (:meth:`wrappers.DynamicsModelTrainer.state_dict`), the number of rollouts seen, and
        for reference the target and ``α``."""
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
                with torch.random.fork_rng(devices=[]):
                    if seed is not None:
                        torch.manual_seed(seed)
                    model = build_dynamics_model(
                        obs_space, action_space,
                        detach_reward=self.model_objective == "paper",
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

    def _progress_remaining(self) -> float:
        algo = self.model
        total = getattr(algo, "_total_timesteps", 0)
        if total > 0:
            return float(min(max(1.0 - algo.num_timesteps / total, 0.0), 1.0))
        return float(algo._current_progress_remaining)

    def _alpha_at(self, progress: float) -> float:
        if callable(self.alpha_schedule):
            return float(self.alpha_schedule(progress))
        if self.alpha_schedule == "linear":
            return self.alpha * progress
        return self.alpha

    def _model_lr_at(self, progress: float) -> float:
        if self.model_lr is None:
            return float(self.model.lr_schedule(progress))
        if callable(self.model_lr):
            return float(self.model_lr(progress))
        return float(self.model_lr)

    def _values(self, obs: torch.Tensor) -> torch.Tensor:
        """``V`` of float observations in observation units, through SB3's preprocessing."""
        policy = self.model.policy
        with torch.no_grad():
            return policy.predict_values(obs.to(policy.device)).reshape(-1).float()

    def _rollout(self, buffer: RolloutBuffer) -> Rollout:
        """The recorded rollout as a :class:`wrappers.Rollout` on the policy's device, with
        ``V(s_{t+1})`` from the buffer, SB3's last values and ``V(final obs)``."""
        algo = self.model
        policy = algo.policy
        device = policy.device
        k, n = self._rewards.shape
        values = np.asarray(buffer.values, dtype=np.float32).reshape(k, n)
        next_values = np.zeros((k, n), dtype=np.float32)
        next_values[:-1] = values[1:]
        last_values = self.locals.get("values")
        if isinstance(last_values, torch.Tensor) and last_values.numel() == n:
            next_values[-1] = last_values.detach().to("cpu", torch.float32).numpy().reshape(n)
        else:
            next_values[-1] = self._values_np(self._obs[k])
        next_obs = self._obs[1:].copy()
        truncated_keys = []
        for (t, i), final in self._final_obs.items():
            next_obs[t, i] = final
            if self._truncated[t, i]:
                truncated_keys.append((t, i))
        # compute_pome zeroes V(s_{t+1}) of terminated steps.
        if truncated_keys:
            finals = np.stack([self._final_obs[key] for key in truncated_keys])
            v = self._values_np(finals)
            for (t, i), value in zip(truncated_keys, v, strict=True):
                next_values[t, i] = value
        assert self._actions is not None

        def dev(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, device=device)

        return Rollout(
            obs=dev(self._obs[:k]),
            actions=dev(self._actions),
            rewards=dev(self._rewards),
            next_obs=dev(next_obs),
            terminated=dev(self._terminated),
            truncated=dev(self._truncated),
            valid=torch.ones((k, n), dtype=torch.bool, device=device),
            values=dev(values),
            next_values=dev(next_values),
            forced=dev(self._forced),
        )

    def _obs_stats(self) -> tuple[np.ndarray, np.ndarray] | None:
        """A copy of VecNormalize's observation mean and ``σ = sqrt(var + ε)``, or ``None``."""
        normalize = self._vec_normalize
        if normalize is None:
            return None
        rms = normalize.obs_rms
        return np.array(rms.mean, copy=True), np.sqrt(rms.var + normalize.epsilon)

    def _obs_norm_drift(self) -> dict[str, float] | None:
        """How far VecNormalize's observation statistics moved during this rollout."""
        start, end = self._obs_stats_start, self._obs_stats()
        if start is None or end is None:
            return None
        (mean0, std0), (mean1, std1) = start, end
        return {
            "mean_shift": float(np.max(np.abs(mean1 - mean0) / std0)),
            "std_change": float(np.max(np.abs(std1 / std0 - 1.0))),
        }

    def _values_np(self, obs: np.ndarray) -> np.ndarray:
        """``V`` of a batch of raw observations, converted as SB3 does (``obs_to_tensor``)."""
        policy = self.model.policy
        tensor = policy.obs_to_tensor(obs)[0]
        with torch.no_grad():
            values = policy.predict_values(tensor)
        return values.detach().to("cpu", torch.float32).numpy().reshape(-1)

    def _log(self, result: PomeResult) -> None:
        valid = result.valid.bool()
        bonuses = result.bonuses.float()[valid]
        record = self.logger.record
        count = bonuses.numel()
        record("pome/bonus_mean", float(bonuses.mean()) if count else float("nan"))
        record("pome/bonus_abs_mean", float(bonuses.abs().mean()) if count else float("nan"))
        record("pome/discrepancy_median", float(result.discrepancy_median))
        record("pome/alpha", float(result.alpha))
        record("pome/model_loss", float(result.model_loss))
        record("pome/reward_model_loss", float(result.reward_model_loss))
        record("pome/model_train_loss", float(result.model_train_loss))
        record("pome/bonus_to_td_ratio", float(result.bonus_to_td_ratio))
        record("pome/clip_share", float(result.clip_share))
        record("pome/reward_discrepancy", float(result.reward_discrepancy_mean))
        record("pome/value_discrepancy", float(result.value_discrepancy_mean))
        drift = self.last_obs_norm_drift or {}
        record("pome/obs_norm_mean_shift", drift.get("mean_shift", float("nan")))
        record("pome/obs_norm_std_change", drift.get("std_change", float("nan")))


# --------------------------------------------------------------------------- Atari envs
def make_atari_vec_env(
    env_id: str = "BreakoutNoFrameskip-v4",
    n_envs: int = 8,
    *,
    seed: int | None = None,
    frame_stack: int = 4,
    env_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """SB3's Atari stack: ``make_atari_env`` + ``VecFrameStack(frame_stack)`` +
    ``VecTransposeImage``, observations ``(frame_stack, 84, 84)`` uint8.

    Registers ale-py's envs with Gymnasium. SB3's ``WarpFrame`` needs OpenCV, which the
    ``sb3`` extra installs (``opencv-python-headless``).
    """
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_atari_env

    try:
        import ale_py
    except ImportError as exc:
        raise ImportError("Atari envs need ale-py: pip install ale-py") from exc
    gym.register_envs(ale_py)
    env = make_atari_env(
        env_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, wrapper_kwargs=wrapper_kwargs
    )
    return VecTransposeImage(VecFrameStack(env, n_stack=frame_stack))
