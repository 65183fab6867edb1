"""What a reward-level bonus gives for one rollout: :class:`IntrinsicResult`.

:func:`wrappers.intrinsic.core.compute_rnd` and :func:`wrappers.intrinsic.core.compute_icm`
return it; :class:`wrappers.intrinsic.RNDVectorWrapper` and
:class:`wrappers.intrinsic.ICMVectorWrapper` put its :meth:`IntrinsicResult.as_info` dict in
``info["intrinsic"]``, and a learner logs :meth:`IntrinsicResult.diagnostics`
(:data:`INTRINSIC_DIAGNOSTICS`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch

__all__ = ["INTRINSIC_DIAGNOSTICS", "IntrinsicResult"]

INTRINSIC_DIAGNOSTICS = (
    "intrinsic_reward_mean",
    "raw_bonus_mean",
    "return_std",
    "bonus_train_loss",
)
"""The names of :meth:`IntrinsicResult.diagnostics`, in its order: what a learner logs per
rollout."""

CRITIC_FIELDS = (
    "intrinsic_values",
    "intrinsic_td_errors",
    "intrinsic_advantages",
    "intrinsic_returns",
)
"""The fields that need an intrinsic critic (``None`` without one)."""


@dataclass
class IntrinsicResult:
    """A reward-level bonus's quantities for one rollout; tensors ``(k, n)`` float32.

    Every tensor is zero where ``valid`` is ``False``. The intrinsic critic's four fields are
    ``None`` when no critic was given.

    Attributes:
        raw_bonus: the bonus before normalisation: RND's ``½ ‖f̂(x) − f(x)‖²``, ICM's
            ``η/2 ‖φ̂(s') − φ(s')‖²``, on the true next observation ``s'_t``.
        intrinsic_rewards: ``r^int_t``, the raw bonus divided by the running std of its
            per-env discounted sum
            (:func:`~wrappers.intrinsic.running_stats.normalize_intrinsic_rewards`).
        valid: bool, the agent's decisions (``Rollout.decisions``): the steps with a bonus.
        intrinsic_values: ``V_int(s_t)``.
        intrinsic_td_errors: ``δ^int_t = r^int_t + γ_int V_int(s'_t) − V_int(s_t)``
            (non-episodic: no terminal mask).
        intrinsic_advantages: ``Â^int_t``, GAE over ``δ^int`` through episode ends.
        intrinsic_returns: ``Â^int_t + V_int(s_t)``, the intrinsic critic's target.
        intrinsic_reward_mean: the mean of ``r^int`` over the valid steps (NaN: none).
        raw_bonus_mean: the mean raw bonus over the valid steps (NaN: none).
        return_std: ``√Var[G]``, the running std that divided the bonus.
        bonus_train_loss: the mean loss of the bonus networks' fit on this rollout (NaN:
            not fitted; whoever fits them fills it in).
        bonus_time_s: seconds spent computing this result.
    """

    raw_bonus: torch.Tensor
    intrinsic_rewards: torch.Tensor
    valid: torch.Tensor
    intrinsic_values: torch.Tensor | None
    intrinsic_td_errors: torch.Tensor | None
    intrinsic_advantages: torch.Tensor | None
    intrinsic_returns: torch.Tensor | None
    intrinsic_reward_mean: float
    raw_bonus_mean: float
    return_std: float
    bonus_train_loss: float = float("nan")
    bonus_time_s: float = 0.0

    @property
    def has_critic(self) -> bool:
        """Whether the intrinsic critic's fields are filled."""
        return self.intrinsic_advantages is not None

    def to_numpy(self) -> dict[str, Any]:
        """Every field that is not ``None``: tensors as float32 numpy arrays (``valid``:
        bool), scalars as floats."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if f.name == "valid":
                out[f.name] = value.detach().to("cpu", torch.bool).numpy()
            elif isinstance(value, torch.Tensor):
                out[f.name] = value.detach().to("cpu", torch.float32).numpy()
            else:
                out[f.name] = float(value)
        return out

    def as_info(self) -> dict[str, Any]:
        """The dict the wrappers put in ``info[info_key]``: :meth:`to_numpy`'s."""
        return self.to_numpy()

    def diagnostics(self) -> dict[str, float]:
        """The rollout's summary numbers, named as in :data:`INTRINSIC_DIAGNOSTICS`."""
        return IntrinsicResult.diagnostics_of(vars(self))

    @staticmethod
    def diagnostics_of(result: Mapping[str, Any]) -> dict[str, float]:
        """:meth:`diagnostics` of a result's fields as a mapping (its :meth:`as_info` dict,
        as a learner receives it in ``info``, or its fields)."""
        return {name: float(result[name]) for name in INTRINSIC_DIAGNOSTICS}
