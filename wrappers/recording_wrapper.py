"""The recording half of a vector-env wrapper that emits a result every ``num_steps`` steps.

:class:`RecordingVectorWrapper` is the base of :class:`wrappers.PomeVectorWrapper` and of
:class:`wrappers.intrinsic.IntrinsicBonusWrapper`: it reads the env's autoreset mode, records
each step into a :class:`~wrappers.recorder.RolloutRecorder` (with the episodes' true final
observations and the forced steps), keeps the values a learner hands over before a step, and
on the step that ends a rollout puts what the subclass's :meth:`_finish_rollout` returns into
``info[info_key]``. The subclass computes its result; this class only records.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from wrappers.pome_core import ValueFn, batched_values
from wrappers.recorder import FORCED_ACTION_KEY, RolloutRecorder

__all__ = ["RecordingVectorWrapper"]


class RecordingVectorWrapper(VectorWrapper):
    """Records rollouts of ``num_steps`` steps and adds a subclass's result to ``info``.

    On every ``num_steps``-th ``step()`` after ``reset()`` (or :meth:`continue_from`) the
    step's ``info`` gets ``info[info_key]``, the dict :meth:`_finish_rollout` returns (with
    ``wrapper_time_s`` set), and ``info["_" + info_key]``, all ``True``; then the next rollout
    starts from the step's observations. Under ``SAME_STEP`` autoreset an episode's true final
    observation is ``info["final_obs"]`` (a Gymnasium object array with its ``_final_obs``
    mask, or a dense array); under ``NEXT_STEP`` the step after an episode end is recorded as
    ``valid = False``; ``info["forced_action"]`` marks the forced steps. ``DISABLED``
    autoreset is refused.

    A subclass sets ``num_steps``, ``info_key``, ``device`` and ``value_batch_size``, calls
    :meth:`_init_autoreset_mode` and :meth:`_allocate` in its ``__init__``, defines
    :meth:`_finish_rollout`, and names itself in the class attributes ``_disabled_error`` and
    ``_final_obs_use`` (the words of its errors).
    """

    _disabled_error: ClassVar[str]
    """The error for an env with ``DISABLED`` autoreset."""
    _final_obs_use: ClassVar[str]
    """What the true final observation is needed for (the end of an error message)."""

    num_steps: int
    """The rollout length ``k``."""
    info_key: str
    """The info key of the results."""
    device: torch.device
    """Where the value passes run."""
    value_batch_size: int
    """The largest batch handed to a value function at once."""
    autoreset_mode: AutoresetMode
    """How the wrapped env resets: ``SAME_STEP`` or ``NEXT_STEP``."""
    last_step_wrapper_time_s: float
    """The seconds the last ``step()`` spent outside the wrapped env's ``step()``: the
    recording on most steps, the result too on the step that ends a rollout."""

    # ------------------------------------------------------------------ set-up
    def _init_autoreset_mode(self, env: VectorEnv, override: AutoresetMode | None) -> None:
        """Sets :attr:`autoreset_mode` from the env's metadata, else from ``override``."""
        mode = env.metadata.get("autoreset_mode", override)
        if mode is None:
            raise ValueError(
                "the env's metadata has no 'autoreset_mode'; pass autoreset_mode=SAME_STEP or "
                "NEXT_STEP to say how it resets"
            )
        mode = AutoresetMode(mode)
        if mode == AutoresetMode.DISABLED:
            raise ValueError(self._disabled_error)
        self.autoreset_mode = mode

    def _allocate(self) -> None:
        """The recorder and the buffers of the provided values."""
        space, action_space = self.env.single_observation_space, self.env.single_action_space
        n, k = self.num_envs, self.num_steps
        self._recorder = RolloutRecorder(
            k, n, space.shape, space.dtype if space.dtype is not None else np.float32,
            action_space.shape, action_space.dtype if action_space.dtype is not None else np.int64,
        )
        self._prev_done = np.zeros(n, dtype=bool)
        """Per env: whether the last step ended an episode (``NEXT_STEP``: this one resets)."""
        self._provided_values = np.zeros((k, n), dtype=np.float32)
        self._provided = np.zeros(k, dtype=bool)
        self._started = False
        self.last_step_wrapper_time_s = 0.0

    # ------------------------------------------------------------------ the subclass's own
    def _finish_rollout(self, info: Mapping[str, Any]) -> dict[str, Any]:
        """The result of the recorded rollout, for ``info[info_key]``; ``info`` is the
        wrapped env's info of the step that ends the rollout."""
        raise NotImplementedError

    # ------------------------------------------------------------------ recording
    @property
    def rollout_step(self) -> int:
        """How many steps of the current rollout have been taken (0 right after one ends)."""
        return self._recorder.t

    def _provide_values(self, values: np.ndarray | torch.Tensor) -> None:
        """Keeps ``values``, shape ``(num_envs,)``, as the values of the current row."""
        if isinstance(values, torch.Tensor):
            values = values.detach().to("cpu", torch.float32).numpy()
        values = np.asarray(values, dtype=np.float32).reshape(-1)
        if values.shape != (self.num_envs,):
            raise ValueError(f"expected {self.num_envs} values, got shape {values.shape}")
        self._provided_values[self._recorder.t] = values
        self._provided[self._recorder.t] = True

    def _recorded_values(self, value_fn: ValueFn, obs: torch.Tensor) -> torch.Tensor:
        """``(k + 1, n)`` values of the recorded observations ``obs`` on :attr:`device`: the
        provided rows, and one batched pass of ``value_fn`` over the rest (``s_k``
        included)."""
        k, n, dev = self.num_steps, self.num_envs, self.device
        values = torch.empty((k + 1, n), device=dev)
        values[:k] = torch.from_numpy(self._provided_values).to(dev)
        rows = torch.tensor([t for t in range(k) if not self._provided[t]] + [k], device=dev)
        values[rows] = batched_values(
            value_fn, obs[rows].reshape(-1, *obs.shape[2:]), self.value_batch_size, dev
        ).reshape(-1, n)
        return values

    # ------------------------------------------------------------------------ env API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Resets the envs and starts a new rollout."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._check_info(info)
        self._start(obs)
        return obs, info

    def continue_from(self, obs: Any) -> None:
        """Starts a new rollout from the observations ``obs`` instead of a reset: for a
        learner that restored the wrapped envs' state itself (a resumed run continuing its
        games in progress). Needs ``SAME_STEP`` autoreset (under ``NEXT_STEP`` the wrapper
        would not know which envs ended an episode on the last step)."""
        if self.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("continue_from needs a SAME_STEP autoreset env")
        self._start(obs)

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
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        self._recorder.record(
            actions, rewards, terminated, truncated, obs,
            final_obs=None if next_step or not dones.any() else self._final_obs_of(dones, info),
            valid=~self._prev_done if next_step else True,
            forced=np.asarray(info.get(FORCED_ACTION_KEY, False), dtype=bool),
        )
        self._prev_done[:] = dones
        result = None
        if self._recorder.full:
            result = self._finish_rollout(info)
            info = dict(info)
            info[self.info_key] = result
            info["_" + self.info_key] = np.ones(self.num_envs, dtype=bool)
            self._recorder.start_next()
            self._provided[:] = False
        elapsed = time.perf_counter() - env_returned
        self.last_step_wrapper_time_s = elapsed
        if result is not None:
            result["wrapper_time_s"] = elapsed
        return obs, rewards, terminated, truncated, info

    # ------------------------------------------------------------------------ internals
    def _start(self, obs: Any) -> None:
        self._recorder.start(obs)
        self._started = True
        self._prev_done[:] = False
        self._provided[:] = False

    def _check_info(self, info: Mapping[str, Any]) -> None:
        if self.info_key in info:
            raise ValueError(
                f"info key {self.info_key!r} is already used by the wrapped env; pass another "
                "info_key"
            )

    def _final_obs_of(self, dones: np.ndarray, info: Mapping[str, Any]) -> dict[int, Any]:
        """``SAME_STEP``: the true final observation of each env that ended an episode."""
        if "final_obs" not in info:
            raise RuntimeError(
                "a SAME_STEP env ended an episode without info['final_obs']; the true final "
                f"observation {self._final_obs_use}"
            )
        final_obs = info["final_obs"]
        mask = np.asarray(info.get("_final_obs", dones), dtype=bool)
        if (dones & ~mask).any():
            raise RuntimeError(
                f"envs {np.flatnonzero(dones & ~mask).tolist()} ended an episode but "
                "info['_final_obs'] does not mark their final observation"
            )
        return {int(i): final_obs[i] for i in np.flatnonzero(dones)}
