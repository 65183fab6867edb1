"""The running statistics a reward-level bonus keeps: a running mean and variance, and the
per-env discounted sum of the bonus whose spread normalises it.

Both are plain data (float64 tensors and a count) with ``state_dict`` / ``load_state_dict``,
so a resumed run restores them exactly, and a checkpoint holds no pickled objects.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

__all__ = ["DiscountedReturnFilter", "RunningMeanStd", "normalize_intrinsic_rewards"]


class RunningMeanStd:
    """The running mean and variance of a stream of batches, per feature of ``shape``.

    Batches are merged with the parallel-variance formula (Chan et al.), as baselines'
    ``RunningMeanStd`` that CleanRL uses: ``count`` starts at ``epsilon`` with mean 0 and
    variance 1, so the first batch all but replaces them.
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4) -> None:
        self.mean = torch.zeros(shape, dtype=torch.float64)
        self.var = torch.ones(shape, dtype=torch.float64)
        self.count = float(epsilon)

    def update(self, batch: torch.Tensor) -> None:
        """Merges ``batch``, shaped ``(samples, *shape)``."""
        batch = batch.detach().to(device="cpu", dtype=torch.float64)
        self.update_from_moments(batch.mean(0), batch.var(0, unbiased=False), batch.shape[0])

    def update_from_moments(
        self, batch_mean: torch.Tensor, batch_var: torch.Tensor, batch_count: int
    ) -> None:
        delta = batch_mean - self.mean
        total = self.count + batch_count
        self.mean = self.mean + delta * (batch_count / total)
        m2 = self.var * self.count + batch_var * batch_count
        m2 = m2 + delta**2 * (self.count * batch_count / total)
        self.var = m2 / total
        self.count = total

    def normalize(self, x: torch.Tensor, clip: float | None = None) -> torch.Tensor:
        """``(x − mean) / √var``, clipped to ``±clip``, in ``x``'s dtype and device."""
        mean = self.mean.to(device=x.device, dtype=x.dtype)
        std = self.var.sqrt().to(device=x.device, dtype=x.dtype)
        out = (x - mean) / std
        return out if clip is None else out.clamp(-clip, clip)

    def state_dict(self) -> dict[str, object]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        mean, var = state["mean"], state["var"]
        if not isinstance(mean, torch.Tensor) or not isinstance(var, torch.Tensor):
            raise TypeError("a RunningMeanStd state holds tensors 'mean' and 'var'")
        if mean.shape != self.mean.shape:
            raise ValueError(
                f"a RunningMeanStd state of shape {tuple(mean.shape)} for one of "
                f"shape {tuple(self.mean.shape)}")
        self.mean = mean.to(torch.float64).clone()
        self.var = var.to(torch.float64).clone()
        self.count = float(state["count"])  # type: ignore[arg-type]


class DiscountedReturnFilter:
    """``G_t = γ_int G_{t−1} + r^int_t``, kept per env over time, across rollouts.

    The spread of ``G`` (its running variance over every env and step seen,
    :class:`RunningMeanStd`) is the scale that divides the bonus: ``r^int_t / √Var[G]``.
    Each env keeps its own sum over time. (CleanRL's ``RewardForwardFilter`` is fed the
    rollout's envs one after another, so its sum runs over envs instead: its issue #360.)
    """

    def __init__(self, gamma: float, num_envs: int) -> None:
        self.gamma = gamma
        self.returns = torch.zeros(num_envs, dtype=torch.float64)

    def update(self, rewards: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Runs the sum over ``rewards`` ``(num_steps, num_envs)``; returns every ``G_t``.

        Where ``valid`` (``(num_steps, num_envs)`` bool) is ``False`` the step is no
        transition of the agent's: the env's sum passes over it unchanged.
        """
        rewards = rewards.detach().to(device="cpu", dtype=torch.float64)
        if rewards.dim() != 2 or rewards.shape[1] != self.returns.shape[0]:
            raise ValueError(
                f"a DiscountedReturnFilter of {self.returns.shape[0]} envs takes rewards "
                f"(num_steps, {self.returns.shape[0]}), got shape {tuple(rewards.shape)}")
        keep = None if valid is None else valid.detach().to("cpu", torch.bool)
        out = torch.empty_like(rewards)
        g = self.returns
        for t in range(rewards.shape[0]):
            step = self.gamma * g + rewards[t]
            g = step if keep is None else torch.where(keep[t], step, g)
            out[t] = g
        self.returns = g
        return out

    def state_dict(self) -> dict[str, object]:
        return {"returns": self.returns.clone(), "gamma": self.gamma}

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        returns = state["returns"]
        if not isinstance(returns, torch.Tensor) or returns.shape != self.returns.shape:
            raise ValueError(f"a DiscountedReturnFilter state for {self.returns.shape[0]} envs "
                             "holds a tensor 'returns' of that length")
        self.returns = returns.to(torch.float64).clone()
        self.gamma = float(state["gamma"])  # type: ignore[arg-type]


def normalize_intrinsic_rewards(
    rewards: torch.Tensor,
    returns_filter: DiscountedReturnFilter,
    returns_rms: RunningMeanStd,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """``r^int_t / √Var[G]``: runs ``returns_filter`` over the rollout's ``rewards``, merges
    every ``G_t`` of it (``num_steps · num_envs`` samples; with ``valid``, those of the valid
    steps only) into ``returns_rms``, then divides.

    The statistics are updated before they are used, as CleanRL does, so a rollout's bonus is
    scaled by a spread that includes it.
    """
    discounted = returns_filter.update(rewards, valid)
    if valid is not None:
        discounted = discounted[valid.detach().to("cpu", torch.bool)]
    if discounted.numel() > 0:
        returns_rms.update_from_moments(
            discounted.mean(), discounted.var(unbiased=False), discounted.numel())
    return rewards / returns_rms.var.sqrt().to(device=rewards.device, dtype=rewards.dtype)
