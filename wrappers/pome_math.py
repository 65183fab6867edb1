"""The equations of POME (Pan et al., AAAI 2019), one function each.

Every function takes rollout-shaped tensors ``(num_steps, num_envs)`` and is a direct
transcription of one equation of the paper (``../shared/paper/pome_aaai2019.tex``):

======================================  =================================================
function                                paper
======================================  =================================================
:func:`model_free_target`               ``Q*_f,t = r_t + γ V(s_{t+1})``  (eq. target-model-free)
:func:`through_forced_steps`            the same target over a semi-MDP step: a decision and
                                        the forced steps that follow it (below)
:func:`model_based_target`              ``Q*_b,t = r̂(s_t,a_t) + γ V(T̂(s_t,a_t))``
                                        (eq. target-model-based)
:func:`td_error`                        ``δ_t = Q*_f,t − V(s_t)`` (eq. td-err / td-err-phi) and
                                        ``δ̃_t = Q*_b,t − V(s_t)`` (eq. td-err-phi-mb)
:func:`discrepancy`                     ``ε_t = |Q*_b,t − Q*_f,t|`` (discrepancy of targets)
:func:`discrepancy_median`              ``ε̄ = Median(ε_1, …, ε_m)`` (Algorithm 1, line 11)
:func:`reward_discrepancy`              ``|r̂(s_t,a_t) − r_t|``, the reward part of ``ε_t``
:func:`value_discrepancy`               ``γ |V(T̂(s_t,a_t)) − V(s_{t+1})|``, its value part
:func:`exploration_bonus`               ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` (eq. deltapome-clip);
                                        ``α · (ε_t − ε̄)`` without the clip (an ablation)
:func:`pome_td_error`                   ``δ^POME_t = δ_t + bonus_t`` (eq. deltapome-clip)
:func:`clip_binds`                      ``|ε_t − ε̄| > |δ_t|``: where the clip sets the bonus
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

Forced steps. A step whose action the env chose in place of the agent's (``forced``: ppo2's
``FireResetEnv`` relaunch after a lost life, an action shield, a scripted sequence) is no
decision of the agent, but it is part of the environment's dynamics after the last decision.
Its reward and its discount belong to that decision, and the advantage recursion passes
through it: the decision and the forced steps that follow it in the same episode are one
semi-MDP step. For a decision at ``t`` followed by forced steps ``t+1 … t+m``:

* ``Q*_f,t = r_t + γ r_{t+1} + … + γ^m r_{t+m} + γ^{m+1} V(s_{t+m+1})`` (each ``γ`` times
  ``1 − terminated`` of its step), computed backwards by :func:`through_forced_steps`; the
  part beyond ``r_t + γ V(s_{t+1})`` is the *forced continuation*
  ``c_t = (r_{t+1} + … + γ^{m} V(s_{t+m+1})) − V(s_{t+1})``, zero without forced steps;
* ``Q*_b,t = r̂(s_t,a_t) + γ (V(T̂(s_t,a_t)) + c_t)``: the model predicts the one step it is
  asked about (the agent's action), and both targets share the continuation the env forced,
  which is known; so ``ε_t = |Q*_b,t − Q*_f,t|`` is the model's one-step discrepancy;
* ``Â_t = δ_t + λ γ^{m+1} Â_{t+m+1}``: ``λ`` once per decision, ``γ`` once per env step.

Forced steps that follow no decision of the same episode and rollout (after a terminal
lost life, or at the start of a rollout) contribute nothing, as ppo2's hidden relaunch steps
do. A forced step has no advantage and is left out of the median, of the PPO loss and of
model training (its recorded action is not the one the env executed).

Algorithm 1 of the paper prints the advantage recursion as ``Â_t = δ_t + Â_{t+1}``, without
the ``γλ`` factor; equation adv-pome, which the text derives it from, has it. We follow the
equation.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "clip_binds",
    "discrepancy",
    "discrepancy_median",
    "exploration_bonus",
    "forced_step_chain",
    "generalized_advantages",
    "model_based_target",
    "model_free_target",
    "pome_td_error",
    "reward_discrepancy",
    "td_error",
    "through_forced_steps",
    "value_discrepancy",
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


def through_forced_steps(
    rewards: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    passes_on: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The model-free target over semi-MDP steps, and the forced continuation ``c_t``.

    ``passes_on[t]``: step ``t + 1`` is a forced step of the same episode (see
    :func:`forced_step_chain`). Computed backwards as ``Q*_f,t = r_t + γ (1 − terminated_t)
    B_t`` with ``B_t = Q*_f,t+1`` where ``passes_on[t]``, else ``V(s_{t+1})``; returns
    ``(Q*_f, c)`` with ``c_t = B_t − V(s_{t+1})``. Without forced steps it is
    :func:`model_free_target` and ``c = 0``.
    """
    if not bool(passes_on.any()):
        targets = model_free_target(rewards, next_values, terminated, gamma)
        return targets, torch.zeros_like(targets)
    not_terminal = 1.0 - terminated.to(rewards.dtype)
    targets = torch.empty_like(rewards)
    bootstrap = next_values.clone()
    for t in reversed(range(rewards.shape[0])):
        if t + 1 < rewards.shape[0]:
            bootstrap[t] = torch.where(passes_on[t], targets[t + 1], next_values[t])
        targets[t] = rewards[t] + gamma * not_terminal[t] * bootstrap[t]
    return targets, bootstrap - next_values


def forced_step_chain(
    forced: torch.Tensor, valid: torch.Tensor, episode_continues: torch.Tensor
) -> torch.Tensor:
    """``passes_on[t]``: step ``t + 1`` is a valid forced step of the episode step ``t`` is in
    (so the recursion of step ``t`` passes through it). False at the rollout's last step."""
    passes_on = torch.zeros_like(forced, dtype=torch.bool)
    passes_on[:-1] = forced[1:].bool() & valid[1:].bool() & episode_continues[:-1].bool()
    return passes_on


def model_based_target(
    predicted_rewards: torch.Tensor,
    predicted_next_values: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    forced_continuation: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Q*_b,t = r̂(s_t,a_t) + γ (1 − terminated_t) (V(T̂(s_t,a_t)) + c_t)``.

    ``c_t``, the forced continuation of :func:`through_forced_steps`, is zero (``None``)
    unless forced steps follow step ``t``.
    """
    not_terminal = 1.0 - terminated.to(predicted_rewards.dtype)
    if forced_continuation is not None:
        predicted_next_values = predicted_next_values + forced_continuation
    return predicted_rewards + gamma * not_terminal * predicted_next_values


def td_error(target: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``δ_t = Q*_t − V(s_t)`` for either target (eq. td-err-phi, td-err-phi-mb)."""
    return target - values


def discrepancy(model_based: torch.Tensor, model_free: torch.Tensor) -> torch.Tensor:
    """The discrepancy of targets ``ε_t = |Q*_b,t − Q*_f,t|``."""
    return (model_based - model_free).abs()


def reward_discrepancy(predicted_rewards: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
    """The reward part of ``ε_t``: ``|r̂(s_t,a_t) − r_t|``."""
    return (predicted_rewards - rewards).abs()


def value_discrepancy(
    predicted_next_values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """The value part of ``ε_t``: ``γ (1 − terminated_t) |V(T̂(s_t,a_t)) − V(s_{t+1})|``.

    ``Q*_b,t − Q*_f,t = (r̂ − r) + γ (1 − terminated_t) (V(T̂) − V(s_{t+1}))`` (a forced
    continuation is in both targets and cancels), so ``ε_t`` is at most the sum of this and
    :func:`reward_discrepancy`, and equals it when the two errors have one sign.
    """
    not_terminal = 1.0 - terminated.to(predicted_next_values.dtype)
    return gamma * not_terminal * (predicted_next_values - next_values).abs()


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
    *,
    clip: bool = True,
) -> torch.Tensor:
    """The centred, clipped exploration value ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)``.

    ``clip=False`` drops the clip, ``α · (ε_t − ε̄)``: not the paper's (its clip keeps the
    bonus within ``α|δ_t|``), an ablation of what the clip does.
    """
    centred = discrepancies - median
    if not clip:
        return alpha * centred
    bound = td_errors.abs()
    return alpha * torch.maximum(torch.minimum(centred, bound), -bound)


def clip_binds(
    discrepancies: torch.Tensor, median: torch.Tensor | float, td_errors: torch.Tensor
) -> torch.Tensor:
    """Where the clip of :func:`exploration_bonus` binds: ``|ε_t − ε̄| > |δ_t|`` (bool).

    There the bonus is ``±α|δ_t|``, the most the clip allows, whatever ε's size (without the
    clip, where it would bind).
    """
    return (discrepancies - median).abs() > td_errors.abs()


def pome_td_error(td_errors: torch.Tensor, bonuses: torch.Tensor) -> torch.Tensor:
    """``δ^POME_t = δ_t + α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` (eq. deltapome-clip)."""
    return td_errors + bonuses


def generalized_advantages(
    deltas: torch.Tensor,
    episode_continues: torch.Tensor,
    valid: torch.Tensor,
    gamma: float,
    gae_lambda: float,
    forced: torch.Tensor | None = None,
) -> torch.Tensor:
    """``Â_t = Σ_j (γλ)^j δ_{t+j}``, summed until the episode ends or the rollout does.

    Computed backwards as ``Â_t = valid_t · (δ_t + γλ · continues_t · Â_{t+1})`` with
    ``Â_k = 0``, where ``continues_t`` is 0 when step ``t`` terminated or truncated. Given
    ``δ^POME`` this is eq. adv-pome; given the model-free ``δ`` it is standard GAE.

    A valid ``forced`` step is no decision: its advantage is 0 and the recursion passes
    through it with the discount ``γ · continues_t`` alone, so a decision followed by ``m``
    forced steps gets ``Â_t = δ_t + λ γ^{m+1} Â_{t+m+1}`` (``δ_t`` over the semi-MDP step,
    :func:`through_forced_steps`).
    """
    if deltas.device.type == "cpu" and not deltas.requires_grad:
        # The same recursion, operation for operation, on NumPy views: a step of it on a few
        # envs costs a few NumPy calls instead of a dozen torch dispatches.
        return torch.from_numpy(_generalized_advantages_numpy(
            deltas.detach().numpy(), episode_continues.numpy(), valid.numpy(), gamma,
            gae_lambda, None if forced is None else forced.numpy(),
        ))
    advantages = torch.zeros_like(deltas)
    carry = torch.zeros_like(deltas[0])
    keep = episode_continues.to(deltas.dtype)
    mask = valid.to(deltas.dtype)
    if forced is None:
        for t in reversed(range(deltas.shape[0])):
            carry = mask[t] * (deltas[t] + gamma * gae_lambda * keep[t] * carry)
            advantages[t] = carry
        return advantages
    passing = (forced.bool() & valid.bool()).to(deltas.dtype)
    decision = mask * (1.0 - passing)
    for t in reversed(range(deltas.shape[0])):
        advantage = decision[t] * (deltas[t] + gamma * gae_lambda * keep[t] * carry)
        advantages[t] = advantage
        carry = advantage + passing[t] * gamma * keep[t] * carry
    return advantages


def _generalized_advantages_numpy(
    deltas: np.ndarray,
    episode_continues: np.ndarray,
    valid: np.ndarray,
    gamma: float,
    gae_lambda: float,
    forced: np.ndarray | None,
) -> np.ndarray:
    """:func:`generalized_advantages` on NumPy arrays, in the same order of operations (so
    the same float32 numbers)."""
    dtype = deltas.dtype
    advantages = np.zeros_like(deltas)
    carry = np.zeros_like(deltas[0])
    keep = episode_continues.astype(dtype)
    mask = valid.astype(dtype)
    coef = dtype.type(gamma * gae_lambda)
    if forced is None:
        for t in reversed(range(deltas.shape[0])):
            carry = mask[t] * (deltas[t] + coef * keep[t] * carry)
            advantages[t] = carry
        return advantages
    passing = (forced.astype(bool) & valid.astype(bool)).astype(dtype)
    decision = mask * (dtype.type(1.0) - passing)
    discount = dtype.type(gamma)
    for t in reversed(range(deltas.shape[0])):
        advantage = decision[t] * (deltas[t] + coef * keep[t] * carry)
        advantages[t] = advantage
        carry = advantage + passing[t] * discount * keep[t] * carry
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
