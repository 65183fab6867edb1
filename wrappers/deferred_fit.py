"""The model's fit started at one rollout's end and joined later: :class:`DeferredFit`.

:class:`wrappers.PomeVectorWrapper` (through :class:`~wrappers.wrapper_state.WrapperState`)
and :class:`wrappers.sb3.PomeCallback` both run their ``model_fit="background"`` and
``"process"`` fits through it: it builds the thread (:class:`~wrappers.background_fit.
BackgroundFit`) or the worker process (:class:`~wrappers.process_fit.ProcessFit`) on the first
fit, keeps a trainer setting changed while a fit is in flight for after that fit, and stops
the thread or the process on :meth:`DeferredFit.close`.

Example (``"inline"`` starts nothing: a join finds nothing in flight):

    >>> fits = DeferredFit("inline")
    >>> fits.in_flight, fits.join(), fits.runner
    (False, None, None)
"""

from __future__ import annotations

from typing import Any

from wrappers.background_fit import BackgroundFit, ModelFit
from wrappers.choices import MODEL_FITS
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.pome_data import Rollout
from wrappers.process_fit import ProcessFit
from wrappers.validation import check_choice

__all__ = ["DeferredFit"]


class DeferredFit:
    """One deferred fit of the dynamics model at a time, and the trainer settings set meanwhile.

    Args:
        mode: one of :data:`~wrappers.choices.MODEL_FITS`; ``"background"`` fits on a thread,
            ``"process"`` in a worker process (``"inline"``: the caller fits at once and
            never calls :meth:`start`).
    """

    def __init__(self, mode: str) -> None:
        self.mode = check_choice("model_fit", mode, MODEL_FITS)
        self.runner: BackgroundFit | ProcessFit | None = None
        """The thread's or the process's fit: built on the first :meth:`start`, dropped by
        :meth:`close`."""
        self._trainer: DynamicsModelTrainer | None = None
        self._pending: dict[str, Any] = {}
        """Trainer settings set while a fit was in flight: ``attribute → value``."""

    @property
    def in_flight(self) -> bool:
        """Whether a fit was started and not yet joined."""
        return self.runner is not None and self.runner.in_flight

    def start(
        self, trainer: DynamicsModelTrainer, rollout: Rollout, info: dict[str, Any]
    ) -> None:
        """Starts ``trainer``'s fit of a copy of ``rollout``; ``info`` gets NaN as its
        ``model_train_loss`` and ``model_train_time_s`` until the join writes them."""
        info["model_train_loss"] = info["model_train_time_s"] = float("nan")
        if self.runner is None:
            self.runner = ProcessFit() if self.mode == "process" else BackgroundFit()
        self.runner.fit(trainer, rollout, info)
        self._trainer = trainer

    def join(self) -> ModelFit | None:
        """Waits for the fit in flight and returns its loss and seconds (``None``: none in
        flight); then hands the trainer the settings set meanwhile. Interrupted while it
        waits (``KeyboardInterrupt``), the fit and the settings stay pending."""
        try:
            return None if self.runner is None else self.runner.join()
        finally:
            if not self.in_flight:
                for attr, value in self._pending.items():
                    setattr(self._trainer, attr, value)
                self._pending.clear()

    def setting(self, trainer: DynamicsModelTrainer, attr: str) -> Any:
        """A trainer setting as set last (a pending one, while a fit is in flight)."""
        return self._pending[attr] if attr in self._pending else getattr(trainer, attr)

    def set(self, trainer: DynamicsModelTrainer, attr: str, value: Any) -> None:
        """Sets a trainer setting now, or after the fit in flight (which keeps the one it
        started with, as in sequence)."""
        if self.in_flight:
            self._pending[attr] = value
        else:
            setattr(trainer, attr, value)

    def close(self) -> None:
        """Joins the fit in flight and stops its thread or process (a later :meth:`start`
        builds them again); interrupted while it waits, it leaves both as they are."""
        try:
            self.join()
        finally:
            if not self.in_flight:
                runner, self.runner = self.runner, None
                if runner is not None:
                    runner.close()
