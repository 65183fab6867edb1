"""A reward-level bonus as a Gymnasium vector-env wrapper: the base of RND's and ICM's.

:class:`IntrinsicBonusWrapper` records the transitions that pass through it (a
:class:`~wrappers.recorder.RolloutRecorder`, as :class:`wrappers.PomeVectorWrapper` does), and
every ``num_steps`` steps hands the rollout to its bonus's core function
(:func:`~wrappers.intrinsic.core.compute_rnd` or :func:`~wrappers.intrinsic.core.compute_icm`),
puts the result in ``info[info_key]``, then fits the bonus's networks on the rollout with a
:class:`~wrappers.intrinsic.bonus_trainer.BonusTrainer`. It changes neither the observations,
the rewards nor the episode ends, so it stacks with :class:`wrappers.PomeVectorWrapper` in
either order, each with its own info key. The bonuses themselves are
:mod:`wrappers.intrinsic.bonus_wrappers`' (:class:`~wrappers.intrinsic.RNDVectorWrapper`,
:class:`~wrappers.intrinsic.ICMVectorWrapper`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from wrappers.intrinsic.bonus_trainer import BonusLoss, BonusTrainer
from wrappers.intrinsic.core import ValueFn, bonus_batch
from wrappers.intrinsic.result import IntrinsicResult
from wrappers.intrinsic.returns import combined_advantages
from wrappers.intrinsic.running_stats import DiscountedReturnFilter, RunningMeanStd
from wrappers.model_trainer import shuffle_generator
from wrappers.pome_core import batched_values
from wrappers.pome_data import Rollout
from wrappers.recording_wrapper import RecordingVectorWrapper
from wrappers.validation import (
    check_callable,
    check_int,
    check_non_empty_str,
    check_non_negative,
    check_unit_interval,
)

__all__ = ["IntrinsicBonusWrapper"]


class IntrinsicBonusWrapper(RecordingVectorWrapper):
    """Records rollouts and emits a reward-level bonus's results in ``info[info_key]``.

    On the ``num_steps``-th ``step()`` after ``reset()`` (and every ``num_steps`` after), the
    step's ``info`` gets ``info[info_key]``: the
    :meth:`~wrappers.intrinsic.result.IntrinsicResult.as_info` dict (``raw_bonus``,
    ``intrinsic_rewards``, ``valid`` as ``(num_steps, num_envs)`` arrays;
    with ``int_value_fn`` also ``intrinsic_values``, ``intrinsic_td_errors``,
    ``intrinsic_advantages``, ``intrinsic_returns``; the scalars ``intrinsic_reward_mean``,
    ``raw_bonus_mean``, ``return_std``, ``bonus_train_loss``, ``bonus_time_s``,
    ``bonus_train_time_s``, ``wrapper_time_s``), and ``info["_" + info_key]``, all ``True``.
    With ``extrinsic_key`` the dict also holds ``advantages``, ``ext_coef · Â^ext + int_coef ·
    Â^int`` with ``Â^ext`` the ``advantages`` of ``info[extrinsic_key]`` on the same step (the
    results of a :class:`wrappers.PomeVectorWrapper` beneath this one, with the same
    ``num_steps``): with ``int_coef = 0`` and ``ext_coef = 1`` they are ``Â^ext``'s numbers
    exactly.

    The bonus is computed with the networks as they were before the rollout; the networks are
    then fitted on the rollout's decisions (``epochs`` passes of ``minibatches``).

    Episodes, as :class:`wrappers.PomeVectorWrapper` reads them: under ``SAME_STEP`` autoreset
    the true final observation of an episode is ``info["final_obs"]`` (what the bonus is
    computed on and the critic's ``V_int(s')``); under ``NEXT_STEP`` the step after an episode
    end is the reset, no transition: no bonus, passed over. A step whose
    ``info["forced_action"]`` is ``True`` is no decision of the agent's either. ``DISABLED``
    autoreset is refused. The intrinsic return runs on through episode ends (non-episodic),
    and the running statistics carry on through ``reset()``. The recording (``reset``,
    ``step``, ``continue_from``, ``rollout_step``) is the base class
    :class:`~wrappers.recording_wrapper.RecordingVectorWrapper`'s.

    A base class: a bonus subclasses it, builds its networks and their loss and hands the loss
    to ``_init_trainer``, and defines ``_compute`` (its core function on a rollout) and, where
    it keeps statistics of its own, ``_before_fit``, ``_extra_state`` and
    ``_load_extra_state``.

    Args:
        env: the vector env (``SAME_STEP`` or ``NEXT_STEP`` autoreset).
        int_value_fn: ``V_int``, the user's intrinsic critic: float observations ``(B,
            *obs_shape)`` on ``device`` → ``(B,)`` or ``(B, 1)``, called under ``no_grad``;
            ``None``: only the rewards are emitted.
        num_steps: rollout length ``k``.
        int_gamma: ``γ_int`` of the discounted sum that normalises the bonus and of the
            intrinsic advantages.
        gae_lambda: ``λ`` of the intrinsic advantages.
        ext_coef: ``c_ext``, the extrinsic advantage's weight in the combined one (``>= 0``;
            CleanRL's 2); an attribute a learner may change between rollouts.
        int_coef: ``c_int``, the intrinsic advantage's weight (``>= 0``; CleanRL's 1); an
            attribute too.
        extrinsic_key: the info key whose ``advantages`` the combined advantage weighs
            (``"pome"`` above a :class:`wrappers.PomeVectorWrapper`), or ``None``; needs
            ``int_value_fn``.
        lr: the networks' learning rate (:class:`~wrappers.intrinsic.bonus_trainer.BonusTrainer`'s
            ``lr``, as are the next three); an attribute a learner may anneal.
        epochs: passes over each rollout when fitting the networks; 0 freezes them.
        minibatches: minibatches per pass.
        max_grad_norm: clip the networks' gradient norm to this, or ``None``.
        device: where the networks and value passes run.
        info_key: the info key of the results; refused if the inner env already uses it.
        seed: seeds the networks' initial weights and the fit's generator; ``None``: fresh
            entropy.
        value_batch_size: the largest batch handed to ``int_value_fn`` and to the networks.
        autoreset_mode: overrides ``env.metadata["autoreset_mode"]`` when the env has none.

    Raises:
        ValueError: an argument is out of range (a negative coefficient, …), the autoreset
            mode is ``DISABLED`` or unknown, or ``extrinsic_key`` has no ``int_value_fn``.
        TypeError: ``int_value_fn`` is not callable, or an integer argument is no ``int``.
    """

    _disabled_error = (
        "an intrinsic-bonus wrapper needs an env that resets itself: autoreset mode DISABLED "
        "is not supported, use SAME_STEP or NEXT_STEP"
    )
    _final_obs_use = "is what the bonus is computed on"

    def __init__(
        self,
        env: VectorEnv,
        *,
        int_value_fn: ValueFn | None = None,
        num_steps: int = 128,
        int_gamma: float = 0.99,
        gae_lambda: float = 0.95,
        ext_coef: float = 2.0,
        int_coef: float = 1.0,
        extrinsic_key: str | None = None,
        lr: float = 1e-3,
        epochs: int = 4,
        minibatches: int = 4,
        max_grad_norm: float | None = 0.5,
        device: str | torch.device = "cpu",
        info_key: str = "intrinsic",
        seed: int | None = None,
        value_batch_size: int = 1024,
        autoreset_mode: AutoresetMode | None = None,
    ) -> None:
        super().__init__(env)
        self.int_value_fn = (None if int_value_fn is None
                             else check_callable("int_value_fn", int_value_fn))
        self.num_steps = check_int("num_steps", num_steps)
        self.int_gamma = check_unit_interval("int_gamma", int_gamma)
        self.gae_lambda = check_unit_interval("gae_lambda", gae_lambda)
        self.ext_coef = ext_coef
        self.int_coef = int_coef
        self.info_key = check_non_empty_str("info_key", info_key)
        if extrinsic_key is not None:
            check_non_empty_str("extrinsic_key", extrinsic_key)
            if self.int_value_fn is None:
                raise ValueError("extrinsic_key combines the extrinsic advantages with the "
                                 "intrinsic ones: pass an int_value_fn too")
        self.extrinsic_key = extrinsic_key
        self.value_batch_size = check_int("value_batch_size", value_batch_size)
        self.device = torch.device(device)
        self._trainer_settings = {"lr": lr, "epochs": epochs, "minibatches": minibatches,
                                  "max_grad_norm": max_grad_norm}
        self.init_generator = shuffle_generator(seed)
        """Draws the networks' initial weights."""
        self.fit_generator = shuffle_generator(None if seed is None else seed + 1)
        """Shuffles the fit's minibatches (and draws RND's update mask)."""
        self._init_autoreset_mode(env, autoreset_mode)
        self.returns_filter = DiscountedReturnFilter(self.int_gamma, self.num_envs)
        """The per-env discounted sum of the raw bonus."""
        self.returns_rms = RunningMeanStd()
        """The running spread of that sum, which divides the bonus."""
        self.trainer: BonusTrainer
        self._allocate()

    def _init_trainer(self, loss: BonusLoss) -> None:
        """Moves the loss's networks to :attr:`device` and builds :attr:`trainer` on them."""
        loss.networks.to(self.device)
        self.trainer = BonusTrainer(loss, self.fit_generator, **self._trainer_settings)

    # ------------------------------------------------------------------ the bonus's own
    def _compute(self, rollout: Rollout, int_values: torch.Tensor | None,
                 int_next_values: torch.Tensor | None) -> IntrinsicResult:
        """The bonus's core function on ``rollout``."""
        raise NotImplementedError

    def _before_fit(self, rollout: Rollout) -> None:
        """What the bonus updates between its result and its fit (nothing by default)."""

    def _extra_state(self) -> dict[str, Any]:
        """The bonus's own running statistics, for :meth:`state_dict`."""
        return {}

    def _load_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`_extra_state`."""

    # ------------------------------------------------------------------ settings
    @property
    def ext_coef(self) -> float:
        """``c_ext`` of the combined advantage."""
        return self._ext_coef

    @ext_coef.setter
    def ext_coef(self, value: float) -> None:
        self._ext_coef = check_non_negative("ext_coef", value)

    @property
    def int_coef(self) -> float:
        """``c_int`` of the combined advantage."""
        return self._int_coef

    @int_coef.setter
    def int_coef(self, value: float) -> None:
        self._int_coef = check_non_negative("int_coef", value)

    @property
    def lr(self) -> float:
        """The networks' learning rate (the trainer's); a learner may anneal it."""
        return self.trainer.lr

    @lr.setter
    def lr(self, value: float) -> None:
        self.trainer.lr = value

    def provide_intrinsic_values(self, values: np.ndarray | torch.Tensor) -> None:
        """Hands over ``V_int(s_t)`` of the current observations, shape ``(num_envs,)``,
        before the ``step()`` that acts from them; the wrapper then does not evaluate
        ``int_value_fn`` on them (the numbers must be that function's)."""
        self._provide_values(values)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The networks, their optimizer and the fit's generator (the trainer's), the
        running statistics and the coefficients."""
        return {
            "trainer": self.trainer.state_dict(),
            "returns_filter": self.returns_filter.state_dict(),
            "returns_rms": self.returns_rms.state_dict(),
            "ext_coef": self.ext_coef,
            "int_coef": self.int_coef,
            **self._extra_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores what :meth:`state_dict` saved."""
        self.trainer.load_state_dict(state["trainer"])
        self.returns_filter.load_state_dict(state["returns_filter"])
        self.returns_rms.load_state_dict(state["returns_rms"])
        self.ext_coef = state["ext_coef"]
        self.int_coef = state["int_coef"]
        self._load_extra_state(state)

    # ------------------------------------------------------------------ internals
    def _intrinsic_values(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``V_int(s_t)`` and ``V_int(s'_t)`` of the recorded rollout (``None`` without a
        critic): one pass over the observations not provided (``s_k`` included) and one over
        the episodes' final observations."""
        if self.int_value_fn is None:
            return None, None
        dev = self.device
        recorder = self._recorder
        values = self._recorded_values(
            self.int_value_fn, torch.from_numpy(recorder.obs).to(dev))
        next_values = values[1:].clone()
        if recorder.final_obs:
            keys = list(recorder.final_obs)
            finals = torch.from_numpy(np.stack([recorder.final_obs[key] for key in keys]))
            next_values[[key[0] for key in keys], [key[1] for key in keys]] = batched_values(
                self.int_value_fn, finals.to(dev), self.value_batch_size, dev)
        return values[:self.num_steps], next_values

    def _finish_rollout(self, info: Mapping[str, Any]) -> dict[str, Any]:
        """Record → :class:`~wrappers.pome_data.Rollout` → the bonus's result → its fit."""
        k, n, dev = self.num_steps, self.num_envs, self.device
        rollout = self._recorder.rollout(
            dev, values=lambda obs: torch.zeros((k + 1, n), device=dev),
            final_values=lambda finals: torch.zeros(len(finals), device=dev))
        int_values, int_next_values = self._intrinsic_values()
        result = self._compute(rollout, int_values, int_next_values)
        out = result.as_info()
        if self.extrinsic_key is not None:
            out["advantages"] = self._combined(info, out)
        fit_started = time.perf_counter()
        self._before_fit(rollout)
        batch = bonus_batch(rollout)
        terms = self.trainer.fit(batch) if batch.obs.shape[0] > 0 else {}
        out["bonus_train_loss"] = terms.get("loss", float("nan"))
        out["bonus_train_time_s"] = time.perf_counter() - fit_started
        return out

    def _combined(self, info: Mapping[str, Any], out: Mapping[str, Any]) -> np.ndarray:
        """``ext_coef · Â^ext + int_coef · Â^int``, ``Â^ext`` from ``info[extrinsic_key]``."""
        extrinsic = info.get(self.extrinsic_key)  # type: ignore[arg-type]
        if not isinstance(extrinsic, Mapping) or "advantages" not in extrinsic:
            raise RuntimeError(
                f"info[{self.extrinsic_key!r}] has no 'advantages' on the step that ends this "
                f"rollout: stack {type(self).__name__} above the wrapper that writes them, "
                "with the same num_steps")
        ext = torch.from_numpy(np.asarray(extrinsic["advantages"], dtype=np.float32))
        intrinsic = torch.from_numpy(out["intrinsic_advantages"])
        if ext.shape != intrinsic.shape:
            raise ValueError(
                f"info[{self.extrinsic_key!r}]['advantages'] has shape {tuple(ext.shape)}, the "
                f"intrinsic ones {tuple(intrinsic.shape)}: give both wrappers the same num_steps")
        return combined_advantages(ext, intrinsic, self.ext_coef, self.int_coef).numpy().copy()

