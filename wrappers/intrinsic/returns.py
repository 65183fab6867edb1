"""The intrinsic critic's equations, shared by every reward-level bonus (RND, ICM).

A reward-level bonus ``r^int_t`` gets a critic of its own, ``V_int``, beside the task's
``V_ext``; the policy follows the weighted sum of the two advantages. Every function takes
rollout-shaped tensors ``(num_steps, num_envs)``, time-major, as :mod:`wrappers.pome_math`
does:

======================================  =================================================
function                                quantity
======================================  =================================================
:func:`intrinsic_td_error`              ``δ^int_t = r^int_t + γ_int V_int(s'_t) − V_int(s_t)``,
                                        no ``1 − terminated``: the intrinsic return is
                                        non-episodic
:func:`intrinsic_advantages`            ``Â^int_t = δ^int_t + γ_int λ Â^int_{t+1}`` over the
                                        whole rollout, through episode ends
:func:`intrinsic_returns`               ``R^int_t = Â^int_t + V_int(s_t)``, the target of
                                        ``L_v^int``
:func:`intrinsic_value_loss`            ``L_v^int = ½ mean_t (V_int(s_t) − R^int_t)²``,
                                        unclipped
:func:`combined_advantages`             ``Â_t = c_ext Â^ext_t + c_int Â^int_t``
======================================  =================================================

Non-episodic (Burda et al. 2018, CleanRL's ``ppo_rnd_envpool.py``, ``int_nextnonterminal =
1``): an episode's end is no end of novelty, so the intrinsic return flows on into the next
episode. ``s'_t`` is the true next observation (the final one where step ``t`` ended an
episode), so a game over keeps its bootstrap ``γ_int V_int(s'_t)``, and ``Â^int_{t+1}`` is the
next episode's first advantage. A step that is no transition (``valid = False``: the reset step
of ``NEXT_STEP`` autoreset, a step the env forced) has ``Â^int = 0`` and the sum passes over
it to the next valid step.
"""

from __future__ import annotations

import torch

__all__ = [
    "combined_advantages",
    "intrinsic_advantages",
    "intrinsic_returns",
    "intrinsic_td_error",
    "intrinsic_value_loss",
]


def intrinsic_td_error(
    intrinsic_rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``δ^int_t = r^int_t + γ_int V_int(s'_t) − V_int(s_t)``, with no terminal mask.

    ``values`` is ``V_int(s_t)``, ``next_values`` is ``V_int(s'_t)`` at the true next
    observation, both ``(num_steps, num_envs)``.
    """
    return intrinsic_rewards + gamma * next_values - values


def intrinsic_advantages(
    td_errors: torch.Tensor,
    gamma: float,
    gae_lambda: float,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Â^int_t = δ^int_t + γ_int λ Â^int_{t'}``, ``t'`` the next valid step of the env.

    The recursion runs through episode ends (non-episodic) and starts from 0 after the last
    step of the rollout (the bootstrap is in ``δ^int`` of that step). Invalid steps get 0 and
    are passed over.
    """
    if valid is None:
        valid = torch.ones_like(td_errors, dtype=torch.bool)
    advantages = torch.zeros_like(td_errors)
    carry = torch.zeros_like(td_errors[0])
    for t in reversed(range(td_errors.shape[0])):
        step = td_errors[t] + gamma * gae_lambda * carry
        advantages[t] = torch.where(valid[t], step, torch.zeros_like(step))
        carry = torch.where(valid[t], step, carry)
    return advantages


def intrinsic_returns(advantages: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``R^int_t = Â^int_t + V_int(s_t)``: the regression target of the intrinsic critic."""
    return advantages + values


def intrinsic_value_loss(
    new_values: torch.Tensor, returns: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``L_v^int = ½ mean (V_int(s_t) − R^int_t)²`` over the samples (``mask``: the valid ones),
    unclipped, as CleanRL's ``int_v_loss``."""
    squared = (new_values - returns) ** 2
    if mask is None:
        return 0.5 * squared.mean()
    weights = mask.to(squared.dtype)
    return 0.5 * (squared * weights).sum() / weights.sum().clamp_min(1.0)


def combined_advantages(
    extrinsic: torch.Tensor, intrinsic: torch.Tensor, ext_coef: float, int_coef: float
) -> torch.Tensor:
    """``Â_t = c_ext Â^ext_t + c_int Â^int_t``: what the policy loss is given.

    With ``int_coef = 0`` and ``ext_coef = 1`` this is ``Â^ext`` itself, bit for bit.
    """
    if int_coef == 0.0:
        return extrinsic * ext_coef if ext_coef != 1.0 else extrinsic
    return ext_coef * extrinsic + int_coef * intrinsic
