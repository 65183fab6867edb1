"""The equations of POME (Pan et al., AAAI 2019), one function each.

Every function takes rollout-shaped tensors ``(num_steps, num_envs)`` and is a direct
transcription of one equation of the paper (``../shared/paper/pome_aaai2019.tex``):

======================================  =================================================
function                                paper
======================================  =================================================
:func:`model_free_target`               ``Q*_f,t = r_t + γ V(s_{t+1})``  (eq. target-model-free)
:func:`model_based_target`              ``Q*_b,t = r̂(s_t,a_t) + γ V(T̂(s_t,a_t))``
                                        (eq. target-model-based)
:func:`td_error`                        ``δ_t = Q*_f,t − V(s_t)`` (eq. td-err / td-err-phi) and
                                        ``δ̃_t = Q*_b,t − V(s_t)`` (eq. td-err-phi-mb)
:func:`discrepancy`                     ``ε_t = |Q*_b,t − Q*_f,t|`` (discrepancy of targets)
:func:`discrepancy_median`              ``ε̄ = Median(ε_1, …, ε_m)`` (Algorithm 1, line 11)
:func:`exploration_bonus`               ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` (eq. deltapome-clip)
:func:`pome_td_error`                   ``δ^POME_t = δ_t + bonus_t`` (eq. deltapome-clip)
:func:`generalized_advantages`          ``Â_t = Σ_j (γλ)^j δ_{t+j}`` within an episode
                                        (eq. td-err-k and eq. adv-pome)
:func:`value_targets`                   ``Â^POME_t + V_t``, the regression target of
                                        ``L_v(φ)`` (eq. L_v)
:func:`value_loss`                      ``L_v(φ) = mean_t [Â_t + V_t − V_φ(s_t)]²``
======================================  =================================================

Episode ends. ``terminated_t`` removes the bootstrap term ``γ V(·)`` from both targets: a
terminal state has no future. A truncated step keeps it, evaluated at the true final
observation. Both cut the advantage sum, so that ``Â_t`` never reaches into the next episode.
Samples that are no transition at all (the reset step of ``NEXT_STEP`` autoreset) are
``valid = False``: they get a zero advantage and are left out of the median.

Algorithm 1 of the paper prints the advantage recursion as ``Â_t = δ_t + Â_{t+1}``, without
the ``γλ`` factor; equation adv-pome, which the text derives it from, has it. We follow the
equation.
"""

from __future__ import annotations

import torch

__all__ = [
    "discrepancy",
    "discrepancy_median",
    "exploration_bonus",
    "generalized_advantages",
    "model_based_target",
    "model_free_target",
    "pome_td_error",
    "td_error",
    "value_loss",
    "value_targets",
]


def model_free_target(
    rewards: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``Q*_f,t = r_t + γ (1 − terminated_t) V(s_{t+1})``, with ``s_{t+1}`` the true next state."""
    return rewards + gamma * (1.0 - terminated.to(rewards.dtype)) * next_values


def model_based_target(
    predicted_rewards: torch.Tensor,
    predicted_next_values: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``Q*_b,t = r̂(s_t,a_t) + γ (1 − terminated_t) V(T̂(s_t,a_t))``."""
    not_terminal = 1.0 - terminated.to(predicted_rewards.dtype)
    return predicted_rewards + gamma * not_terminal * predicted_next_values


def td_error(target: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``δ_t = Q*_t − V(s_t)`` for either target (eq. td-err-phi, td-err-phi-mb)."""
    return target - values


def discrepancy(model_based: torch.Tensor, model_free: torch.Tensor) -> torch.Tensor:
    """The discrepancy of targets ``ε_t = |Q*_b,t − Q*_f,t|``."""
    return (model_based - model_free).abs()


def discrepancy_median(discrepancies: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``ε̄``: the median of ``ε_t`` over the valid samples of the rollout, all envs pooled.

    The median of an even number of samples is the mean of the two middle ones (NumPy's
    definition). Returns a 0-d tensor; ``0`` when no sample is valid.
    """
    pooled = discrepancies[valid.bool()]
    if pooled.numel() == 0:
        return torch.zeros((), dtype=discrepancies.dtype, device=discrepancies.device)
    return torch.quantile(pooled.to(torch.float64), 0.5).to(discrepancies.dtype)


def exploration_bonus(
    discrepancies: torch.Tensor,
    median: torch.Tensor | float,
    td_errors: torch.Tensor,
    alpha: float,
) -> torch.Tensor:
    """The centred, clipped exploration value ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)``."""
    bound = td_errors.abs()
    centred = discrepancies - median
    return alpha * torch.maximum(torch.minimum(centred, bound), -bound)


def pome_td_error(td_errors: torch.Tensor, bonuses: torch.Tensor) -> torch.Tensor:
    """``δ^POME_t = δ_t + α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` (eq. deltapome-clip)."""
    return td_errors + bonuses


def generalized_advantages(
    deltas: torch.Tensor,
    episode_continues: torch.Tensor,
    valid: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> torch.Tensor:
    """``Â_t = Σ_j (γλ)^j δ_{t+j}``, summed until the episode ends or the rollout does.

    Computed backwards as ``Â_t = valid_t · (δ_t + γλ · continues_t · Â_{t+1})`` with
    ``Â_k = 0``, where ``continues_t`` is 0 when step ``t`` terminated or truncated. Given
    ``δ^POME`` this is eq. adv-pome; given the model-free ``δ`` it is standard GAE.
    """
    advantages = torch.zeros_like(deltas)
    lastgaelam = torch.zeros_like(deltas[0])
    keep = episode_continues.to(deltas.dtype)
    mask = valid.to(deltas.dtype)
    for t in reversed(range(deltas.shape[0])):
        lastgaelam = mask[t] * (deltas[t] + gamma * gae_lambda * keep[t] * lastgaelam)
        advantages[t] = lastgaelam
    return advantages


def value_targets(advantages: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """The returns ``Â^POME_t + V_t``: the regression target of ``L_v``."""
    return advantages + values


def value_loss(
    new_values: torch.Tensor, returns: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """``L_v(φ) = (1/T) Σ_t [Â_t + V_t − V_φ(s_t)]²``, optionally a weighted mean."""
    squared = (returns - new_values) ** 2
    if weights is None:
        return squared.mean()
    return (squared * weights).sum() / weights.sum().clamp_min(1.0)
