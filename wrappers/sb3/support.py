"""How :class:`~wrappers.sb3.PomeCallback` reads Stable-Baselines3.

What it supports (:func:`check_supported`, at the start of ``learn``), one step of SB3's
rollout loop as a :meth:`~wrappers.recorder.RolloutRecorder.record` call
(:func:`step_record`: SB3's ``VecEnv`` conventions for episode ends and final observations),
the recorded rollout with the values SB3 computed (:func:`buffer_rollout`), the policy's
values (:func:`tensor_values`, :func:`policy_values`), the progress of
``learn`` the schedules read (:func:`progress_remaining`, :func:`scheduled`), and the drift of
``VecNormalize``'s observation statistics over a rollout (:func:`obs_stats`,
:func:`obs_norm_drift`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecNormalize, unwrap_vec_normalize

from wrappers.pome_data import Rollout
from wrappers.recorder import FORCED_ACTION_KEY, RolloutRecorder

__all__ = [
    "buffer_rollout",
    "check_supported",
    "obs_norm_drift",
    "obs_normalizer",
    "obs_stats",
    "policy_values",
    "progress_remaining",
    "scheduled",
    "step_record",
    "tensor_values",
]

ObsStats = tuple[np.ndarray, np.ndarray]
"""VecNormalize's observation mean and ``σ = sqrt(var + ε)``."""


def check_supported(algo: BaseAlgorithm) -> None:
    """Raises ``TypeError`` for an algorithm, policy or observation space the callback does
    not support (the package's docstring lists them)."""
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
    obs_space = algo.observation_space
    if not isinstance(obs_space, spaces.Box):
        raise TypeError(
            f"PomeCallback needs a Box observation space, got {type(obs_space).__name__}"
        )


def obs_normalizer(algo: BaseAlgorithm) -> VecNormalize | None:
    """The algorithm's ``VecNormalize`` if it normalises observations, else ``None``.

    The callback records what SB3 stores (normalised observations, rewards as the env returns
    them) and reads the statistics only to log their drift.
    """
    env = algo.get_env()
    normalize = None if env is None else unwrap_vec_normalize(env)
    return normalize if normalize is not None and normalize.norm_obs else None


def step_record(loc: dict[str, Any]) -> dict[str, Any]:
    """The arguments of :meth:`~wrappers.recorder.RolloutRecorder.record` for one step of
    SB3's ``collect_rollouts``, from its local variables (after ``env.step``, before SB3
    bootstraps truncations into ``rewards`` in place and before ``rollout_buffer.add``).

    The executed actions (``clipped_actions``, or ``actions``), the rewards as the env returned
    them, ``new_obs``; at an episode's end ``infos[i]["terminal_observation"]`` is the true
    final observation and ``infos[i]["TimeLimit.truncated"]`` tells a truncation from a
    termination. A step an env forced (its info's ``forced_action``) is folded into the
    decision before it; SB3's loss has no mask, so its slot keeps advantage 0 and return V(s).

    Raises:
        RuntimeError: an env ended an episode without ``terminal_observation``.
    """
    infos = loc.get("infos") or ()
    dones = np.asarray(loc["dones"], dtype=bool)
    terminated, truncated, forced = (np.zeros_like(dones) for _ in range(3))
    for i, info in enumerate(infos):
        forced[i] = bool(info.get(FORCED_ACTION_KEY, False))
    final_obs = {}
    for i in np.flatnonzero(dones):
        info = infos[i]
        final = info.get("terminal_observation")
        if final is None:
            raise RuntimeError(
                f"env {i} ended an episode without info['terminal_observation']; "
                "PomeCallback needs SB3's VecEnv conventions"
            )
        final_obs[int(i)] = final
        if info.get("TimeLimit.truncated", False):
            truncated[i] = True
        else:
            terminated[i] = True
    return {
        "actions": loc.get("clipped_actions", loc["actions"]),
        "rewards": loc["rewards"],
        "terminated": terminated,
        "truncated": truncated,
        "next_obs": loc["new_obs"],
        "final_obs": final_obs,
        "forced": forced,
    }


def buffer_rollout(
    recorder: RolloutRecorder, buffer: RolloutBuffer, loc: dict[str, Any],
    policy: ActorCriticPolicy,
) -> Rollout:
    """The recorded rollout as a :class:`wrappers.Rollout` on the policy's device, with
    ``V(s_t)`` from SB3's buffer, ``V(s_k)`` from ``collect_rollouts``' last ``values`` (its
    local variables ``loc``) and ``V(final obs)`` of the truncations from the policy."""
    k, n = recorder.num_steps, recorder.num_envs
    values = np.zeros((k + 1, n), dtype=np.float32)
    values[:k] = np.asarray(buffer.values, dtype=np.float32).reshape(k, n)
    last_values = loc.get("values")
    if isinstance(last_values, torch.Tensor) and last_values.numel() == n:
        values[k] = last_values.detach().to("cpu", torch.float32).numpy().reshape(n)
    else:
        values[k] = policy_values(policy, recorder.obs[k])
    return recorder.rollout(
        policy.device, values=lambda obs: values,
        final_values=lambda obs: policy_values(policy, obs),
    )


def tensor_values(policy: ActorCriticPolicy, obs: torch.Tensor) -> torch.Tensor:
    """``V`` of float observations in observation units, through SB3's preprocessing."""
    with torch.no_grad():
        return policy.predict_values(obs.to(policy.device)).reshape(-1).float()


def policy_values(policy: ActorCriticPolicy, obs: np.ndarray) -> np.ndarray:
    """``V`` of a batch of raw observations, converted as SB3 does (``obs_to_tensor``)."""
    tensor = policy.obs_to_tensor(obs)[0]
    with torch.no_grad():
        values = policy.predict_values(tensor)
    return values.detach().to("cpu", torch.float32).numpy().reshape(-1)


def scheduled(
    schedule: str | float | Callable[[float], float], progress: float, scale: float = 1.0
) -> float:
    """A schedule's value at ``progress_remaining``: a callable's, ``"constant"``'s
    ``scale``, ``"linear"``'s ``scale · progress``, or a number as it is."""
    if callable(schedule):
        return float(schedule(progress))
    if schedule == "constant":
        return float(scale)
    if schedule == "linear":
        return float(scale) * progress
    return float(schedule)


def progress_remaining(algo: BaseAlgorithm) -> float:
    """``1 − num_timesteps / total_timesteps`` of ``learn``, in ``[0, 1]``: what SB3's
    ``train()`` reads for the learning rate of the update after this rollout."""
    total = getattr(algo, "_total_timesteps", 0)
    if total > 0:
        return float(min(max(1.0 - algo.num_timesteps / total, 0.0), 1.0))
    return float(algo._current_progress_remaining)


def obs_stats(normalize: VecNormalize | None) -> ObsStats | None:
    """A copy of VecNormalize's observation mean and ``σ = sqrt(var + ε)``, or ``None``."""
    if normalize is None:
        return None
    rms = normalize.obs_rms
    return np.array(rms.mean, copy=True), np.sqrt(rms.var + normalize.epsilon)


def obs_norm_drift(start: ObsStats | None, end: ObsStats | None) -> dict[str, float] | None:
    """How far VecNormalize's observation statistics moved from ``start`` to ``end``, in units
    of the starting ``σ``: ``mean_shift`` and ``std_change`` (``None`` without them)."""
    if start is None or end is None:
        return None
    (mean0, std0), (mean1, std1) = start, end
    return {
        "mean_shift": float(np.max(np.abs(mean1 - mean0) / std0)),
        "std_change": float(np.max(np.abs(std1 / std0 - 1.0))),
    }
