"""The one schema of what a run logs per iteration: :class:`IterationMetrics`.

The learner fills one record per iteration; ``metrics.csv`` takes its columns from the
record's fields (:data:`METRIC_COLUMNS`, in field order), TensorBoard and W&B its scalars, and
the progress display and ``on_iteration`` callbacks read the same record. Each field carries
its logged name (CleanRL's ``charts/SPS``, ``losses/value_loss``, ...) in its metadata; the
record is also a read-only mapping from those names to the values, so that
``metrics["charts/SPS"]`` and ``dict(metrics)`` work as for a dict. A record that lacks a
field cannot be built, and the logger refuses a mapping with a missing or an unknown name
(:func:`check_keys`), so a renamed metric fails loudly instead of logging NaN.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = ["KEYS", "METRIC_COLUMNS", "IterationMetrics", "check_keys"]


def _metric(key: str, *, csv: bool = True) -> Any:
    """A field logged under ``key``; ``csv=False`` keeps it out of ``metrics.csv``."""
    return field(metadata={"key": key, "csv": csv})


@dataclass(frozen=True)
class IterationMetrics(Mapping[str, float]):
    """What one iteration logs, in the column order of ``metrics.csv``."""

    global_step: int = _metric("global_step")
    """Agent steps over all envs after this iteration."""
    iteration: int = _metric("iteration")
    sps: float = _metric("charts/SPS")
    """Agent steps per second since this call of ``PPOTrainer.train`` began."""
    learning_rate: float = _metric("charts/learning_rate")
    clip_coef: float = _metric("charts/clip_coef")
    episodic_return: float = _metric("charts/episodic_return")
    """Mean raw score of the games that ended in this iteration (NaN: none did)."""
    episodic_length: float = _metric("charts/episodic_length")
    value_loss: float = _metric("losses/value_loss")
    policy_loss: float = _metric("losses/policy_loss")
    entropy: float = _metric("losses/entropy")
    old_approx_kl: float = _metric("losses/old_approx_kl")
    approx_kl: float = _metric("losses/approx_kl")
    clipfrac: float = _metric("losses/clipfrac")
    explained_variance: float = _metric("losses/explained_variance")
    kl_penalty: float = _metric("losses/kl_penalty")
    bonus_mean: float = _metric("pome/bonus_mean")
    bonus_abs_mean: float = _metric("pome/bonus_abs_mean")
    discrepancy_median: float = _metric("pome/discrepancy_median")
    alpha: float = _metric("pome/alpha")
    """The wrapper's α (NaN unless the target is ``pome``)."""
    model_loss: float = _metric("pome/model_loss")
    reward_model_loss: float = _metric("pome/reward_model_loss")
    model_train_loss: float = _metric("pome/model_train_loss")
    rollout_s: float = _metric("time/rollout_s")
    env_s: float = _metric("time/env_s")
    """The raw envs' step time (the wrapper's own time in its steps left out)."""
    policy_s: float = _metric("time/policy_s")
    advantages_s: float = _metric("time/advantages_s")
    model_train_s: float = _metric("time/model_train_s")
    update_s: float = _metric("time/update_s")
    # The CSV keeps the published column order: a new field goes after the last one.
    forced_share: float = _metric("charts/forced_share")
    """Share of this rollout's slots whose action the env forced (``info["forced_action"]``:
    the relaunch after a lost life); they count in ``global_step`` but are no decisions."""
    bonus_to_td_ratio: float = _metric("pome/bonus_to_td_ratio")
    """The bonus's size: ``mean|bonus| / mean|δ|`` over the rollout; at most α by the clip."""
    clip_share: float = _metric("pome/clip_share")
    """Share of the rollout's decisions where the clip binds (``|ε − ε̄| > |δ|``)."""
    reward_discrepancy: float = _metric("pome/reward_discrepancy")
    """``mean |r̂ − r|``: the reward part of ε."""
    value_discrepancy: float = _metric("pome/value_discrepancy")
    """``mean γ|V(T̂) − V(s')|``: the value part of ε."""
    model_fit_wait_s: float = _metric("time/model_fit_wait_s")
    """``model_fit=background``: how long this rollout's end waited for the previous
    rollout's model fit (0 inline); ``time/model_train_s`` is then the fit's own time on its
    thread, beside the update and this rollout."""
    recent_score: float = _metric("recent_score", csv=False)
    """Mean raw score of the last 100 games (progress display, TensorBoard, W&B)."""

    def __getitem__(self, key: str) -> float:
        return getattr(self, _ATTRIBUTE[key])

    def __iter__(self) -> Iterator[str]:
        return iter(KEYS)

    def __len__(self) -> int:
        return len(KEYS)


_ATTRIBUTE: dict[str, str] = {f.metadata["key"]: f.name for f in fields(IterationMetrics)}
KEYS: tuple[str, ...] = tuple(_ATTRIBUTE)
"""Every logged name, in field order."""
METRIC_COLUMNS: tuple[str, ...] = tuple(
    f.metadata["key"] for f in fields(IterationMetrics) if f.metadata["csv"]
)
"""The columns of ``metrics.csv``, in order."""


def check_keys(record: Mapping[str, Any]) -> None:
    """Raises ``ValueError`` unless ``record`` has exactly the names of :data:`KEYS`."""
    if isinstance(record, IterationMetrics):
        return
    missing = [k for k in KEYS if k not in record]
    unknown = [k for k in record if k not in _ATTRIBUTE]
    if missing or unknown:
        raise ValueError(
            "an iteration's metrics must have exactly the fields of IterationMetrics: "
            f"missing {missing or 'none'}, unknown {unknown or 'none'}"
        )
