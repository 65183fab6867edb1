"""RND and ICM on one recorded rollout: a :class:`~wrappers.pome_data.Rollout` in, an
:class:`~wrappers.intrinsic.result.IntrinsicResult` out.

:func:`compute_rnd` and :func:`compute_icm` compute their raw bonus on the rollout's
transitions with the networks as they are, then hand it to :func:`intrinsic_result`, which
both share: the bonus divided by the running std of its per-env discounted sum, and, given an
intrinsic critic, the intrinsic values, TD errors, non-episodic advantages and returns
(:mod:`wrappers.intrinsic.returns`). They train nothing: fitting the networks on the rollout
is :class:`~wrappers.intrinsic.bonus_trainer.BonusTrainer`'s job, on :func:`bonus_batch`,
after the bonus (RND's observation statistics take the rollout in between,
:func:`merge_observations`, as CleanRL's ``ppo_rnd_envpool.py`` orders them).

State. The networks and ``obs_rms`` are only read. ``returns_filter`` and ``returns_rms`` are
advanced by the rollout: the normalisation runs the per-env discounted sum on and merges its
values into the spread before dividing by it, so calling a function twice on one rollout
advances them twice (to compute without advancing them, pass copies: ``load_state_dict``
of their ``state_dict`` into fresh ones). Nothing else is kept.

Steps that are no decision of the agent's (``Rollout.decisions`` is ``False``: the reset step of
``NEXT_STEP`` autoreset, a step the env forced) get no bonus, are passed over by the
discounted sum and by the intrinsic advantage recursion, and are left out of the fit.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch

from wrappers.intrinsic.bonus_trainer import BonusBatch
from wrappers.intrinsic.icm import ICMNetworks, icm_bonus
from wrappers.intrinsic.result import IntrinsicResult
from wrappers.intrinsic.returns import intrinsic_advantages, intrinsic_returns, intrinsic_td_error
from wrappers.intrinsic.rnd import RNDNetworks, rnd_bonus, rnd_input
from wrappers.intrinsic.running_stats import (
    DiscountedReturnFilter,
    RunningMeanStd,
    normalize_intrinsic_rewards,
)
from wrappers.pome_core import batched_values
from wrappers.pome_data import Rollout
from wrappers.validation import check_callable, check_int, check_positive, check_unit_interval

__all__ = [
    "bonus_batch",
    "compute_icm",
    "compute_rnd",
    "icm_raw_bonus",
    "intrinsic_result",
    "merge_observations",
    "rnd_raw_bonus",
]

ValueFn = Callable[[torch.Tensor], torch.Tensor]
"""``V_int``: float observations ``(B, *obs_shape)`` → ``(B,)`` or ``(B, 1)`` values."""


def _flat(tensor: torch.Tensor) -> torch.Tensor:
    """``(k, n, *rest)`` → ``(k·n, *rest)``."""
    return tensor.reshape(-1, *tensor.shape[2:])


def rnd_raw_bonus(
    next_obs: torch.Tensor, networks: RNDNetworks, obs_rms: RunningMeanStd,
    batch_size: int = 1024,
) -> torch.Tensor:
    """``½ ‖f̂(x) − f(x)‖²`` with ``x = clip((s' − μ_obs) / σ_obs, ±5)``, per observation of
    ``next_obs`` ``(B, *obs_shape)``, in chunks of ``batch_size``, without gradients."""
    out = []
    with torch.no_grad():
        for chunk in next_obs.split(batch_size):
            predicted, target = networks(rnd_input(chunk, obs_rms))
            out.append(rnd_bonus(predicted, target).float())
    return torch.cat(out) if out else torch.zeros(0, device=next_obs.device)


def icm_raw_bonus(
    obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, networks: ICMNetworks,
    eta: float = 1.0, batch_size: int = 1024,
) -> torch.Tensor:
    """``η/2 ‖φ̂(s') − φ(s')‖²`` per transition of the batch ``(B, ...)``, in chunks of
    ``batch_size``, without gradients."""
    out = []
    with torch.no_grad():
        for o, a, nxt in zip(obs.split(batch_size), actions.split(batch_size),
                             next_obs.split(batch_size), strict=True):
            next_features, predicted, _ = networks(o, a, nxt)
            out.append(icm_bonus(predicted, next_features, eta).float())
    return torch.cat(out) if out else torch.zeros(0, device=obs.device)


def _on_decisions(
    rollout: Rollout, bonus_of: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """``(k, n)`` float32: ``bonus_of(flat indices of the decisions)`` there, 0 elsewhere."""
    mask = rollout.decisions.reshape(-1)
    raw = torch.zeros(mask.shape[0], device=rollout.rewards.device, dtype=torch.float32)
    index = torch.nonzero(mask).reshape(-1)
    if index.numel() > 0:
        raw[index] = bonus_of(index).to(raw.device, torch.float32)
    return raw.reshape(rollout.num_steps, rollout.num_envs)


def _check_stats(rollout: Rollout, returns_filter: DiscountedReturnFilter) -> None:
    if returns_filter.returns.shape[0] != rollout.num_envs:
        raise ValueError(
            f"the returns filter keeps {returns_filter.returns.shape[0]} envs' sums, the rollout "
            f"has {rollout.num_envs} envs")


def intrinsic_result(
    raw_bonus: torch.Tensor,
    rollout: Rollout,
    returns_filter: DiscountedReturnFilter,
    returns_rms: RunningMeanStd,
    *,
    int_value_fn: ValueFn | None = None,
    int_values: torch.Tensor | None = None,
    int_next_values: torch.Tensor | None = None,
    int_gamma: float = 0.99,
    gae_lambda: float = 0.95,
    value_batch_size: int = 1024,
) -> IntrinsicResult:
    """What every reward-level bonus shares, from its raw bonus ``(k, n)`` on a rollout.

    * ``r^int_t = b_t / √Var[G]``, ``G`` the per-env discounted sum of the raw bonus ``b``
      (``returns_filter``, with ``γ_int`` its own) whose spread ``returns_rms`` keeps; both are
      advanced by this rollout first;
    * with an intrinsic critic (``int_value_fn``, or ``int_values`` and ``int_next_values``
      both given): ``δ^int_t = r^int_t + γ_int V_int(s'_t) − V_int(s_t)``,
      ``Â^int`` their GAE through episode ends, ``R^int = Â^int + V_int(s_t)``.

    Args:
        raw_bonus: ``(k, n)``; its entries where ``rollout.decisions`` is ``False`` are
            ignored (set to 0).
        rollout: the rollout the bonus is of.
        returns_filter: the per-env discounted sum of the raw bonus (advanced).
        returns_rms: the running spread of that sum (advanced).
        int_value_fn: ``V_int`` on float observations ``(B, *obs_shape)``, called under
            ``no_grad`` on ``rollout.obs`` and ``rollout.next_obs`` where ``int_values`` or
            ``int_next_values`` is not given.
        int_values: ``(k, n)`` ``V_int(s_t)``, if the caller has it.
        int_next_values: ``(k, n)`` ``V_int(s'_t)`` at the true next observations.
        int_gamma: ``γ_int`` of the advantages (the filter has its own).
        gae_lambda: ``λ``.
        value_batch_size: the largest batch handed to ``int_value_fn``.
    """
    started = time.perf_counter()
    rollout.check()
    _check_stats(rollout, returns_filter)
    int_gamma = check_unit_interval("int_gamma", int_gamma)
    gae_lambda = check_unit_interval("gae_lambda", gae_lambda)
    value_batch_size = check_int("value_batch_size", value_batch_size)
    if int_value_fn is not None:
        check_callable("int_value_fn", int_value_fn)
    k, n = rollout.num_steps, rollout.num_envs
    dev = rollout.rewards.device
    if tuple(raw_bonus.shape) != (k, n):
        raise ValueError(f"raw_bonus must have shape {(k, n)}, got {tuple(raw_bonus.shape)}")
    valid = rollout.decisions.to(dev)
    raw = torch.where(valid, raw_bonus.to(dev, torch.float32), torch.zeros((), device=dev))
    rewards = normalize_intrinsic_rewards(raw, returns_filter, returns_rms, valid)
    some = bool(valid.any())
    nan = float("nan")
    values = td_errors = advantages = returns = None
    has_critic = not (int_value_fn is None and int_values is None and int_next_values is None)
    if has_critic:
        values = _values(int_value_fn, int_values, rollout.obs, "int_values",
                         (k, n), value_batch_size, dev)
        next_values = _values(int_value_fn, int_next_values, rollout.next_obs,
                              "int_next_values", (k, n), value_batch_size, dev)
        validf = valid.float()
        td_errors = intrinsic_td_error(rewards, values, next_values, int_gamma) * validf
        advantages = intrinsic_advantages(td_errors, int_gamma, gae_lambda, valid)
        returns = intrinsic_returns(advantages, values) * validf
        values = values * validf
    return IntrinsicResult(
        raw_bonus=raw,
        intrinsic_rewards=rewards,
        valid=valid,
        intrinsic_values=values,
        intrinsic_td_errors=td_errors,
        intrinsic_advantages=advantages,
        intrinsic_returns=returns,
        intrinsic_reward_mean=float(rewards[valid].mean()) if some else nan,
        raw_bonus_mean=float(raw[valid].mean()) if some else nan,
        return_std=float(returns_rms.var.sqrt()),
        bonus_time_s=time.perf_counter() - started,
    )


def _values(
    value_fn: ValueFn | None, given: torch.Tensor | None, obs: torch.Tensor, name: str,
    shape: tuple[int, int], batch_size: int, device: torch.device,
) -> torch.Tensor:
    """``given`` as float32 ``shape``, or ``value_fn`` of ``obs`` ``(k, n, *obs_shape)``."""
    if given is not None:
        if tuple(given.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(given.shape)}")
        return given.to(device, torch.float32)
    if value_fn is None:
        raise ValueError(f"{name} is missing and there is no int_value_fn to compute it")
    return batched_values(value_fn, _flat(obs), batch_size, device).reshape(shape)


def compute_rnd(
    rollout: Rollout,
    networks: RNDNetworks,
    obs_rms: RunningMeanStd,
    returns_filter: DiscountedReturnFilter,
    returns_rms: RunningMeanStd,
    *,
    int_value_fn: ValueFn | None = None,
    int_values: torch.Tensor | None = None,
    int_next_values: torch.Tensor | None = None,
    int_gamma: float = 0.99,
    gae_lambda: float = 0.95,
    batch_size: int = 1024,
) -> IntrinsicResult:
    """Random Network Distillation's bonus and intrinsic advantages on one rollout.

    The raw bonus of step ``t`` is ``½ ‖f̂(x_t) − f(x_t)‖²``, ``x_t = clip((s'_t − μ_obs) /
    σ_obs, ±5)`` on the true next observation (:mod:`wrappers.intrinsic.rnd`), with
    ``obs_rms`` as it is; the rest is :func:`intrinsic_result`'s (the arguments of the same
    names are its own; ``batch_size`` also bounds the networks' batches). ``networks`` and
    ``obs_rms`` are not changed; ``returns_filter`` and ``returns_rms`` are advanced.

    Example (CartPole's 4-d observations; one env, three steps, no critic):

        >>> import gymnasium as gym, torch
        >>> from wrappers import Rollout
        >>> from wrappers.intrinsic import (
        ...     DiscountedReturnFilter, RNDNetworks, RunningMeanStd, compute_rnd)
        >>> space = gym.spaces.Box(-5.0, 5.0, (4,))
        >>> networks = RNDNetworks(space, torch.Generator().manual_seed(0), feature_dim=8)
        >>> obs = torch.randn(4, 1, 4, generator=torch.Generator().manual_seed(1))
        >>> rollout = Rollout(
        ...     obs=obs[:3], actions=torch.zeros(3, 1, dtype=torch.long),
        ...     rewards=torch.zeros(3, 1), next_obs=obs[1:],
        ...     terminated=torch.zeros(3, 1, dtype=torch.bool),
        ...     truncated=torch.zeros(3, 1, dtype=torch.bool),
        ...     valid=torch.ones(3, 1, dtype=torch.bool), values=torch.zeros(3, 1))
        >>> result = compute_rnd(rollout, networks, RunningMeanStd((4,)),
        ...                      DiscountedReturnFilter(0.99, 1), RunningMeanStd())
        >>> result.raw_bonus.shape, bool((result.raw_bonus > 0).all())
        (torch.Size([3, 1]), True)
        >>> result.intrinsic_advantages is None        # no intrinsic critic given
        True
    """
    started = time.perf_counter()
    rollout.check()
    batch_size = check_int("batch_size", batch_size)
    obs_shape = tuple(rollout.obs.shape[2:])
    if tuple(obs_rms.mean.shape) != obs_shape:
        raise ValueError(f"obs_rms has shape {tuple(obs_rms.mean.shape)}, the observations "
                         f"{obs_shape}")
    next_obs = _flat(rollout.next_obs)
    raw = _on_decisions(
        rollout, lambda index: rnd_raw_bonus(next_obs[index], networks, obs_rms, batch_size))
    result = intrinsic_result(
        raw, rollout, returns_filter, returns_rms, int_value_fn=int_value_fn,
        int_values=int_values, int_next_values=int_next_values, int_gamma=int_gamma,
        gae_lambda=gae_lambda, value_batch_size=batch_size)
    result.bonus_time_s = time.perf_counter() - started
    return result


def compute_icm(
    rollout: Rollout,
    networks: ICMNetworks,
    returns_filter: DiscountedReturnFilter,
    returns_rms: RunningMeanStd,
    *,
    eta: float = 1.0,
    int_value_fn: ValueFn | None = None,
    int_values: torch.Tensor | None = None,
    int_next_values: torch.Tensor | None = None,
    int_gamma: float = 0.99,
    gae_lambda: float = 0.95,
    batch_size: int = 1024,
) -> IntrinsicResult:
    """The Intrinsic Curiosity Module's bonus and intrinsic advantages on one rollout.

    The raw bonus of step ``t`` is ``η/2 ‖φ̂(s'_t) − φ(s'_t)‖²``, the forward model's error in
    feature space (:mod:`wrappers.intrinsic.icm`), with the networks as they are; the rest is
    :func:`intrinsic_result`'s. ``η > 0`` only scales the raw bonus: the normalisation divides
    the scale out again (up to the running statistics' initial count). ``networks`` are not
    changed; ``returns_filter`` and ``returns_rms`` are advanced.
    """
    started = time.perf_counter()
    rollout.check()
    batch_size = check_int("batch_size", batch_size)
    eta = check_positive("eta", eta)
    obs, actions, next_obs = _flat(rollout.obs), _flat(rollout.actions), _flat(rollout.next_obs)
    raw = _on_decisions(rollout, lambda index: icm_raw_bonus(
        obs[index], actions[index], next_obs[index], networks, eta, batch_size))
    result = intrinsic_result(
        raw, rollout, returns_filter, returns_rms, int_value_fn=int_value_fn,
        int_values=int_values, int_next_values=int_next_values, int_gamma=int_gamma,
        gae_lambda=gae_lambda, value_batch_size=batch_size)
    result.bonus_time_s = time.perf_counter() - started
    return result


def merge_observations(obs_rms: RunningMeanStd, rollout: Rollout) -> None:
    """Merges the rollout's true next observations of its decisions into ``obs_rms``: what
    RND's predictor then trains on (CleanRL merges the rollout's observations after its
    bonus and before the predictor's update)."""
    chosen = _flat(rollout.next_obs)[rollout.decisions.reshape(-1)]
    if chosen.shape[0] > 0:
        obs_rms.update(chosen)


def bonus_batch(rollout: Rollout) -> BonusBatch:
    """The rollout's decisions as a flat :class:`~wrappers.intrinsic.bonus_trainer.BonusBatch`
    ``(s, a, s')`` for :meth:`~wrappers.intrinsic.bonus_trainer.BonusTrainer.fit`."""
    mask = rollout.decisions.reshape(-1)
    return BonusBatch(_flat(rollout.obs)[mask], _flat(rollout.actions)[mask],
                      _flat(rollout.next_obs)[mask])
