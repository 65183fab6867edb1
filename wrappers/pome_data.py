"""The data of one rollout: the :class:`Rollout` POME reads, the :class:`PomeResult` it returns.

:func:`wrappers.compute_pome` maps one to the other. A recorder fills the :class:`Rollout`
(:class:`wrappers.recorder.RolloutRecorder`, under :class:`wrappers.PomeVectorWrapper` and
:class:`wrappers.sb3.PomeCallback`, or any loop of one's own), and a learner logs
:meth:`PomeResult.diagnostics`, the rollout's summary numbers (:data:`DIAGNOSTICS`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch

__all__ = ["DIAGNOSTICS", "PomeResult", "Rollout"]

DIAGNOSTICS = (
    "bonus_mean",
    "bonus_abs_mean",
    "discrepancy_median",
    "alpha",
    "model_loss",
    "reward_model_loss",
    "model_train_loss",
    "bonus_to_td_ratio",
    "clip_share",
    "reward_discrepancy",
    "value_discrepancy",
)
"""The names of :meth:`PomeResult.diagnostics`, in its order: what a learner logs per rollout
(the learner's metrics columns, ``pome/<name>`` in SB3's logger)."""


@dataclass
class Rollout:
    """One rollout as tensors on one device, time-major (``k`` steps, ``n`` envs).

    Step ``t`` of env ``i`` is the transition ``(obs[t, i], actions[t, i], rewards[t, i],
    next_obs[t, i])``. ``next_obs`` is the true ``s_{t+1}``: the final observation of an
    episode where step ``t`` ended one (not the reset observation that follows it).
    ``terminated`` removes the bootstrap ``γ V(s_{t+1})``; ``truncated`` keeps it; both cut
    the advantage sum. ``valid = False`` marks a step that is no transition at all (the
    reset step of ``NEXT_STEP`` autoreset): its advantage is zero, it is left out of the
    median and of model training, and it cuts the advantage sum; its other entries must still
    be finite numbers. ``forced = True`` marks a step whose action the env chose in place of
    the agent's (``info["forced_action"]``): no decision of the agent, but a step of the
    environment after the last decision, whose reward and discount belong to that decision
    (a semi-MDP step, :mod:`wrappers.pome_math`); it gets no advantage and is left out of the
    median and of model training (its recorded action is not the executed one).

    Attributes:
        obs: ``(k, n, *obs_shape)``, the env's dtype (uint8 frames stay uint8).
        actions: ``(k, n, *action_shape)``.
        rewards: ``(k, n)`` float32.
        next_obs: ``(k, n, *obs_shape)``, the true ``s_{t+1}``, final observations included.
        terminated: ``(k, n)`` bool.
        truncated: ``(k, n)`` bool.
        valid: ``(k, n)`` bool.
        values: ``(k, n)`` float32, ``V(s_t)``.
        next_values: ``(k, n)`` float32 ``V(s_{t+1})`` if the caller has it (entries of
            terminated steps are ignored); ``None``: :func:`compute_pome` evaluates
            ``value_fn`` on ``next_obs``.
        forced: ``(k, n)`` bool, or ``None``: no step was forced.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    valid: torch.Tensor
    values: torch.Tensor
    next_values: torch.Tensor | None = None
    forced: torch.Tensor | None = None

    def clone(self) -> Rollout:
        """A copy whose tensors share no memory with this rollout's.

        Tensors that view one storage here (``next_obs`` the rows of ``obs`` after the first,
        as a recorder makes them) view one copy of it in the clone: the span of the storage
        they cover is copied once, where it is no larger than the tensors together.
        """
        tensors = {f.name: getattr(self, f.name) for f in fields(self)}
        copies = _clone_keeping_views({k: t for k, t in tensors.items() if t is not None})
        return Rollout(**{name: copies.get(name) for name in tensors})

    @property
    def decisions(self) -> torch.Tensor:
        """``(k, n)`` bool: the agent's decisions, ``valid`` and not ``forced``."""
        valid = self.valid.bool()
        return valid if self.forced is None else valid & ~self.forced.bool()

    @property
    def num_steps(self) -> int:
        """``k``."""
        return int(self.rewards.shape[0])

    @property
    def num_envs(self) -> int:
        """``n``."""
        return int(self.rewards.shape[1])

    def check(self) -> None:
        """Raises ``ValueError`` if the fields' shapes do not fit together."""
        if self.rewards.dim() != 2:
            raise ValueError(f"rewards must be (k, n), got shape {tuple(self.rewards.shape)}")
        k, n = self.rewards.shape
        step_fields = ["terminated", "truncated", "valid", "values"]
        step_fields += [name for name in ("next_values", "forced")
                        if getattr(self, name) is not None]
        for name in step_fields:
            shape = tuple(getattr(self, name).shape)
            if shape != (k, n):
                raise ValueError(f"{name} must have shape {(k, n)}, got {shape}")
        for name in ("obs", "actions", "next_obs"):
            shape = tuple(getattr(self, name).shape)
            if shape[:2] != (k, n):
                raise ValueError(f"{name} must start with (k, n) = {(k, n)}, got {shape}")
        if self.next_obs.shape != self.obs.shape:
            raise ValueError(
                f"next_obs has shape {tuple(self.next_obs.shape)}, obs "
                f"{tuple(self.obs.shape)}"
            )


def _clone_keeping_views(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Copies of ``tensors``; those that view one storage with one dtype view one copy of the
    span they cover (each its own copy where that span is larger than they are together)."""
    groups: dict[tuple[Any, ...], list[str]] = {}
    for name, tensor in tensors.items():
        key = (tensor.untyped_storage().data_ptr(), tensor.device, tensor.dtype)
        groups.setdefault(key if tensor.numel() > 0 else (name,), []).append(name)
    copies: dict[str, torch.Tensor] = {}
    for names in groups.values():
        views = [tensors[name] for name in names]
        spans = [_storage_span(view) for view in views]
        start, end = min(s for s, _ in spans), max(e for _, e in spans)
        if len(views) == 1 or end - start > sum(view.numel() for view in views):
            copies.update((name, view.clone()) for name, view in zip(names, views, strict=True))
            continue
        base = views[0].as_strided((end - start,), (1,), start).clone()
        for name, view in zip(names, views, strict=True):
            copies[name] = base.as_strided(view.shape, view.stride(), view.storage_offset() - start)
    return copies


def _storage_span(tensor: torch.Tensor) -> tuple[int, int]:
    """The elements ``[first, last + 1)`` of its storage that a non-empty tensor reads."""
    first = tensor.storage_offset()
    return first, first + sum((n - 1) * s for n, s in zip(tensor.shape, tensor.stride(),
                                                          strict=True)) + 1


@dataclass
class PomeResult:
    """Every quantity of one rollout under its paper name; tensors ``(k, n)`` float32.

    The timing fields and ``model_train_loss`` belong to the recorder: :func:`compute_pome`
    sets ``advantage_time_s`` to its own run time and leaves the others at their defaults,
    for whoever then trains the model (``model_train_loss``, ``model_train_time_s``) and
    records the rollout (``wrapper_time_s``) to fill in.

    Attributes:
        advantages: ``Â_t`` (the POME, GAE or model-based advantages, as the target says).
        returns: ``Â_t + V(s_t)``, the value target.
        model_free_returns: ``Â^GAE_t + V(s_t)`` with ``Â^GAE`` the GAE of the plain ``δ``:
            the value target without the bonus (``returns`` itself when the target is
            ``"model_free"``), for a critic kept clean of the exploration bonus.
        values: ``V(s_t)``.
        td_errors: ``δ_t = Q_f − V(s_t)``.
        pome_td_errors: the ``δ`` the advantages sum: ``δ^POME`` for ``"pome"``, ``δ`` for
            ``"model_free"``, ``δ̃ = Q_b − V(s_t)`` for ``"model_based"``.
        model_free_targets: ``Q_f``.
        model_based_targets: ``Q_b`` (NaN without a model).
        discrepancies: ``ε_t = |Q_b − Q_f|`` (NaN without a model).
        reward_discrepancies: ``|r̂(s_t,a_t) − r_t|``, the reward part of ``ε_t`` (NaN
            without a model).
        value_discrepancies: ``γ|V(T̂(s_t,a_t)) − V(s_{t+1})|``, its value part (0 at a
            terminal step; NaN without a model); ``ε_t`` is at most the sum of the two.
        bonuses: ``α · clip(ε_t − ε̄, −|δ_t|, |δ_t|)`` (zero unless the target is ``"pome"``).
        valid: bool, the agent's decisions (``Rollout.decisions``): the samples of the PPO
            loss; every quantity above is zero (or NaN) where it is ``False``.
        forced: bool, the steps the env forced (``Rollout.forced``; all ``False`` if none).
        discrepancy_median: ``ε̄`` (NaN unless the target is ``"pome"``).
        alpha: ``α``.
        model_loss: ``L_T`` of the model on this rollout's valid transitions (NaN: no model).
        reward_model_loss: ``L_r`` likewise.
        bonus_to_td_ratio: the bonus's size, ``mean|bonus_t| / mean|δ_t|`` over the valid
            samples; at most ``α`` by the clip (NaN unless the target is ``"pome"``).
        clip_share: the share of valid samples where the clip binds, ``|ε_t − ε̄| > |δ_t|``
            (NaN unless the target is ``"pome"``).
        reward_discrepancy_mean: ``mean |r̂ − r|`` over the valid samples (NaN: no model).
        value_discrepancy_mean: ``mean γ|V(T̂) − V(s')|`` likewise.
        model_train_loss: the mean loss of the model's update on this rollout (NaN: none).
        model_train_time_s: seconds spent training the model on this rollout.
        advantage_time_s: seconds spent on value passes, model predictions and the math.
        wrapper_time_s: seconds the recorder spent on this rollout in all (NaN: not recorded).
    """

    advantages: torch.Tensor
    returns: torch.Tensor
    model_free_returns: torch.Tensor
    values: torch.Tensor
    td_errors: torch.Tensor
    pome_td_errors: torch.Tensor
    model_free_targets: torch.Tensor
    model_based_targets: torch.Tensor
    discrepancies: torch.Tensor
    reward_discrepancies: torch.Tensor
    value_discrepancies: torch.Tensor
    bonuses: torch.Tensor
    valid: torch.Tensor
    forced: torch.Tensor
    discrepancy_median: float
    alpha: float
    model_loss: float
    reward_model_loss: float
    bonus_to_td_ratio: float
    clip_share: float
    reward_discrepancy_mean: float
    value_discrepancy_mean: float
    model_train_loss: float = float("nan")
    model_train_time_s: float = 0.0
    advantage_time_s: float = 0.0
    wrapper_time_s: float = float("nan")

    def to_numpy(self) -> dict[str, Any]:
        """Every field: tensors as float32 (``valid``: bool) numpy arrays, scalars as floats."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("valid", "forced"):
                out[f.name] = value.detach().to("cpu", torch.bool).numpy()
            elif isinstance(value, torch.Tensor):
                out[f.name] = value.detach().to("cpu", torch.float32).numpy()
            else:
                out[f.name] = float(value)
        return out

    def as_info(self) -> dict[str, Any]:
        """The dict :class:`wrappers.PomeVectorWrapper` puts in ``info[info_key]``.

        The same keys, in the same order, and the same numbers as :meth:`to_numpy`.
        """
        return self.to_numpy()

    def diagnostics(self) -> dict[str, float]:
        """The rollout's summary numbers, named as in :data:`DIAGNOSTICS`, in that order.

        ``bonus_mean`` and ``bonus_abs_mean`` are the mean bonus and mean ``|bonus|`` over the
        valid samples (NaN without any), ``reward_discrepancy`` and ``value_discrepancy``
        the fields ``reward_discrepancy_mean`` and ``value_discrepancy_mean``, the others
        the fields of their names.
        """
        fields_now = {**vars(self), "valid": self.valid.bool(), "bonuses": self.bonuses.float()}
        return PomeResult.diagnostics_of(fields_now)

    @staticmethod
    def diagnostics_of(result: Mapping[str, Any]) -> dict[str, float]:
        """:meth:`diagnostics` of a result's fields as a mapping: its :meth:`as_info` dict
        (numpy arrays, as a learner receives it in ``info``) or its fields as tensors."""
        bonuses = result["bonuses"][result["valid"]]
        some = len(bonuses) > 0
        nan = float("nan")
        return {
            "bonus_mean": float(bonuses.mean()) if some else nan,
            "bonus_abs_mean": float(abs(bonuses).mean()) if some else nan,
            "discrepancy_median": float(result["discrepancy_median"]),
            "alpha": float(result["alpha"]),
            "model_loss": float(result["model_loss"]),
            "reward_model_loss": float(result["reward_model_loss"]),
            "model_train_loss": float(result["model_train_loss"]),
            "bonus_to_td_ratio": float(result["bonus_to_td_ratio"]),
            "clip_share": float(result["clip_share"]),
            "reward_discrepancy": float(result["reward_discrepancy_mean"]),
            "value_discrepancy": float(result["value_discrepancy_mean"]),
        }

