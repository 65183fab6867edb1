"""Recording a rollout step by step, into the :class:`~wrappers.pome_data.Rollout` POME reads.

:class:`RolloutRecorder` holds one rollout's buffers (observations ``s_0 … s_k``, actions,
rewards, episode ends, the steps that are transitions and the steps an env forced, and the
true final observations of the episodes that ended), records one vector-env step at a time,
and turns the record into a :class:`~wrappers.pome_data.Rollout` on a device, with the
values of the truncated episodes' final observations.
:class:`wrappers.recording_wrapper.RecordingVectorWrapper` (Gymnasium: the base of
:class:`wrappers.PomeVectorWrapper` and of the intrinsic-bonus wrappers) and
:class:`wrappers.sb3.PomeCallback` (Stable-Baselines3) are each an adapter that reads one step
of their framework into :meth:`RolloutRecorder.record`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from wrappers.pome_data import Rollout

__all__ = ["FORCED_ACTION_KEY", "RolloutRecorder"]

FORCED_ACTION_KEY = "forced_action"
"""Info key of a per-env bool array an env may return: ``True`` where this step executed an
action of the env's own in place of the agent's (FIRE after a lost life, as ppo2's
``FireResetEnv`` does). Such a step is no decision of the agent (``Rollout.forced``): its
reward and discount belong to the decision before it in the same episode, it gets no
advantage, and the PPO loss and the model's training leave it out (``valid = False`` in the
result). Both recorders read it: from the vector env's ``info`` (the wrapper) and from each
env's ``infos[i]`` (the SB3 callback)."""


class RolloutRecorder:
    """The buffers of one rollout of ``num_steps`` steps of ``num_envs`` envs, as numpy arrays.

    Row ``t`` of :attr:`obs` is ``s_t`` (``num_steps + 1`` rows: the last is the observation
    the next rollout starts from); the step buffers have ``num_steps`` rows. A step's true
    next state is ``obs[t + 1]``, or, where the step ended an episode, the final
    observation it recorded (the reset observation follows it in ``obs``).

    Example (two envs, two steps; env 1's episode is truncated at step 0):

        >>> import numpy as np, torch
        >>> recorder = RolloutRecorder(2, 2, (1,), np.float32, (), np.int64)
        >>> recorder.start(np.array([[0.0], [10.0]]))
        >>> recorder.record(np.array([0, 1]), np.array([1.0, 2.0]), np.array([False, False]),
        ...                 np.array([False, True]), np.array([[1.0], [0.0]]),
        ...                 final_obs={1: np.array([11.0])})
        >>> recorder.record(np.array([1, 1]), np.array([0.5, 0.5]), np.array([True, False]),
        ...                 np.array([False, False]), np.array([[0.0], [1.0]]),
        ...                 final_obs={0: np.array([2.0])})
        >>> recorder.full
        True
        >>> rollout = recorder.rollout(
        ...     "cpu", values=lambda obs: obs[..., 0],
        ...     final_values=lambda finals: torch.from_numpy(finals[..., 0]))
        >>> rollout.next_obs[..., 0]
        tensor([[ 1., 11.],
                [ 2.,  1.]])
        >>> rollout.next_values     # V(s_{t+1}); V(final obs) of the truncation
        tensor([[ 1., 11.],
                [ 0.,  1.]])

    Args:
        num_steps: ``k``.
        num_envs: ``n``.
        obs_shape: one observation's shape.
        obs_dtype: the observations' dtype (final observations are stored in it too).
        action_shape: one env's action shape, with ``action_dtype`` its dtype; ``None``: taken
            from the first recorded step's actions.
        action_dtype: see ``action_shape``.
    """

    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        obs_shape: tuple[int, ...],
        obs_dtype: Any,
        action_shape: tuple[int, ...] | None = None,
        action_dtype: Any = None,
    ) -> None:
        k, n = num_steps, num_envs
        self.num_steps, self.num_envs = k, n
        self.obs = np.zeros((k + 1, n, *obs_shape), dtype=obs_dtype)
        self.actions: np.ndarray | None = None
        if action_shape is not None:
            self.actions = np.zeros((k, n, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros((k, n), dtype=np.float32)
        self.terminated = np.zeros((k, n), dtype=bool)
        self.truncated = np.zeros((k, n), dtype=bool)
        self.valid = np.ones((k, n), dtype=bool)
        self.forced = np.zeros((k, n), dtype=bool)
        self.final_obs: dict[tuple[int, int], np.ndarray] = {}
        """``(t, env) → s_{t+1}``: the true final observation of an episode that step ``t``
        ended, where it differs from ``obs[t + 1]`` (the reset observation)."""
        self.t = 0
        """The steps recorded in this rollout."""

    @property
    def full(self) -> bool:
        """Whether all ``num_steps`` steps are recorded."""
        return self.t == self.num_steps

    def start(self, obs: Any) -> None:
        """Starts a rollout from the observations ``obs`` (``s_0``)."""
        self.obs[0] = obs
        self.final_obs.clear()
        self.t = 0

    def start_next(self) -> None:
        """Starts the next rollout from the last one's ``s_k``."""
        self.start(self.obs[self.num_steps])

    def record(
        self,
        actions: Any,
        rewards: Any,
        terminated: np.ndarray,
        truncated: np.ndarray,
        next_obs: Any,
        *,
        final_obs: Mapping[int, Any] | None = None,
        valid: np.ndarray | bool = True,
        forced: np.ndarray | bool = False,
    ) -> None:
        """Records step ``t``: the actions taken, the rewards, the episode ends and ``s_{t+1}``.

        ``next_obs`` is what the envs return (the reset observation where an episode ended);
        ``final_obs`` maps an env that ended an episode to its true final observation;
        ``valid`` is ``False`` where the step is no transition and ``forced`` ``True``
        where the env chose the action (:class:`~wrappers.pome_data.Rollout`).

        Raises:
            RuntimeError: the rollout already has ``num_steps`` steps.
        """
        t = self.t
        if t >= self.num_steps:
            raise RuntimeError(f"a rollout of {self.num_steps} steps is already recorded")
        actions = np.asarray(actions)
        if self.actions is None:
            self.actions = np.zeros((self.num_steps, *actions.shape), dtype=actions.dtype)
        self.actions[t] = actions.reshape(self.actions.shape[1:])
        self.rewards[t] = rewards
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.valid[t] = valid
        self.forced[t] = forced
        for i, final in (final_obs or {}).items():
            self.final_obs[(t, int(i))] = np.array(final, dtype=self.obs.dtype, copy=True)
        self.obs[t + 1] = next_obs
        self.t = t + 1

    def rollout(
        self,
        device: str | torch.device,
        *,
        values: Callable[[torch.Tensor], torch.Tensor],
        final_values: Callable[[np.ndarray], Any],
    ) -> Rollout:
        """The recorded rollout as tensors on ``device``, with ``V(s_t)`` and ``V(s_{t+1})``.

        Args:
            device: where the rollout's tensors are.
            values: ``V`` of every row: the observations ``(k + 1, n, *obs_shape)`` on
                ``device`` (as stored) → ``(k + 1, n)`` values of ``s_0 … s_k``.
            final_values: ``V`` of the final observations of the truncated episodes, a
                numpy batch ``(m, *obs_shape)`` → ``m`` values (a tensor or an array); not
                called without truncations. (A terminated step needs none:
                :func:`~wrappers.compute_pome` sets its ``V(s_{t+1})`` to zero.)

        ``obs``, ``next_obs`` and ``actions`` may share memory with the buffers (on the
        CPU): use the rollout before recording the next one.
        """
        k = self.num_steps
        dev = torch.device(device)
        assert self.actions is not None, "record a step first"
        obs = torch.from_numpy(self.obs).to(dev)
        values_all = torch.as_tensor(values(obs), device=dev, dtype=torch.float32)
        truncated = torch.from_numpy(self.truncated).to(dev)

        # The true next state s_{t+1}: the next row, or the final observation of an episode.
        next_obs = obs[1:]
        next_values = values_all[1:].clone()
        if self.final_obs:
            next_obs = next_obs.clone()
            keys = list(self.final_obs)
            finals = np.stack([self.final_obs[key] for key in keys])
            t_idx = torch.tensor([key[0] for key in keys], device=dev)
            e_idx = torch.tensor([key[1] for key in keys], device=dev)
            next_obs[t_idx, e_idx] = torch.from_numpy(finals).to(dev)
            trunc_sel = truncated[t_idx, e_idx]
            if bool(trunc_sel.any()):
                chosen = trunc_sel.cpu().numpy()
                next_values[t_idx[trunc_sel], e_idx[trunc_sel]] = torch.as_tensor(
                    final_values(finals[chosen]), device=dev, dtype=torch.float32
                ).reshape(-1)
        return Rollout(
            obs=obs[:k],
            actions=torch.from_numpy(self.actions).to(dev),
            rewards=torch.from_numpy(self.rewards).to(dev),
            next_obs=next_obs,
            terminated=torch.from_numpy(self.terminated).to(dev),
            truncated=truncated,
            valid=torch.from_numpy(self.valid).to(dev),
            values=values_all[:k],
            next_values=next_values,
            forced=torch.from_numpy(self.forced).to(dev),
        )
