"""An iteration's metrics row: what the learner records of it, and when it is written.

:func:`iteration_metrics` fills the one :class:`~pome_cli.runs.metrics.IterationMetrics` of an
iteration from its rollout's wrapper results, its update's losses, its games and its phase
times. :class:`HeldRow` holds that row back while the rollout's model fit runs beside the
update and the next rollout (``model_fit`` ``background`` or ``process``): the row holds the
fit's loss and seconds, so it is written once the fit is joined, at the end of the next
rollout. On a checkpoint's iteration, the last one and a stop, the learner joins the fit
after the update and writes the row at once, so that a checkpoint never runs ahead of
``metrics.csv``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from pome_cli.learning import schedules
from pome_cli.learning.episodes import EpisodeStats
from pome_cli.learning.timing import PhaseTimer, StepRate
from pome_cli.runs.config import Config
from pome_cli.runs.metrics import IterationMetrics
from wrappers import PomeResult, PomeVectorWrapper

__all__ = ["HeldRow", "iteration_metrics"]


def iteration_metrics(
    cfg: Config,
    *,
    global_step: int,
    iteration: int,
    pome_info: dict[str, Any],
    losses: dict[str, float],
    episodes: EpisodeStats,
    timer: PhaseTimer,
    step_rate: StepRate,
    fit_wait_s: float,
) -> IterationMetrics:
    """The record of the iteration just completed (``pome_info``: the wrapper's results for
    its rollout; ``fit_wait_s``: how long the rollout's end waited for the fit in flight)."""
    diagnostics = PomeResult.diagnostics_of(pome_info)
    if cfg.pome.target != "pome":
        diagnostics["alpha"] = float("nan")
    return IterationMetrics(
        global_step=global_step,
        iteration=iteration,
        sps=step_rate.per_second(global_step),
        learning_rate=schedules.learning_rate(cfg, iteration),
        clip_coef=schedules.clip_coef(cfg, iteration),
        episodic_return=episodes.mean_score,
        episodic_length=episodes.mean_length,
        forced_share=float(np.mean(pome_info["forced"])),
        **losses,
        **diagnostics,
        rollout_s=timer.seconds("rollout"),
        env_s=timer.seconds("env"),
        policy_s=timer.seconds("policy"),
        advantages_s=pome_info["advantage_time_s"],
        model_train_s=pome_info["model_train_time_s"],
        update_s=timer.seconds("update"),
        model_fit_wait_s=fit_wait_s,
        recent_score=episodes.recent_mean_score,
    )


class HeldRow:
    """At most one iteration's row, held back until its rollout's model fit is joined.

    ``hold`` takes a row and its rollout's ``pome_info``; ``flush`` writes it through
    ``log`` with the fit's loss and seconds, as the wrapper wrote them into ``pome_info``
    (``join``: after joining the fit in flight; else the fit was joined already, by the
    next rollout's end). With ``model_fit`` ``inline`` the fit ran in the rollout's last step
    and the row is written as it was built.
    """

    def __init__(
        self, wrapper: PomeVectorWrapper, model_fit: str, log: Callable[[IterationMetrics], None]
    ) -> None:
        self._wrapper = wrapper
        self._model_fit = model_fit
        self._log = log
        self._row: tuple[IterationMetrics, dict[str, Any]] | None = None

    def hold(self, metrics: IterationMetrics, pome_info: dict[str, Any]) -> None:
        """Holds ``metrics`` back (a row held already is a bug: it would be lost)."""
        assert self._row is None, "the previous row was not flushed"
        self._row = (metrics, pome_info)

    def flush(self, *, join: bool) -> None:
        """Writes the held row, if any (``join``: after joining the fit in flight)."""
        if self._row is None:
            return
        metrics, pome_info = self._row
        self._row = None
        if self._model_fit != "inline":
            if join:
                self._wrapper.wait_model_fit()
            metrics = dataclasses.replace(
                metrics,
                model_train_loss=float(pome_info["model_train_loss"]),
                model_train_s=float(pome_info["model_train_time_s"]),
            )
        self._log(metrics)
