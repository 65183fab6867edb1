"""The dynamics model's fit on a thread of its own: :class:`BackgroundFit`.

POME's bonus for rollout ``k + 1`` needs the model only as it stood after its fit on rollout
``k``, so that fit can run while the learner updates its policy on rollout ``k`` and collects
rollout ``k + 1``. :class:`BackgroundFit` runs one fit at a time on one worker thread and
hands its result over when joined. The fit reads a copy of the rollout (the recorder's buffers
are refilled meanwhile) and nothing the learner writes, and torch releases the GIL inside its
kernels, so the fit uses a free CPU core where there is one.

The worker thread takes the process's torch thread count (torch initialises a thread's
intra-op threads from it on its first parallel operator), so the fit's kernels run as they
would inline.

Example:

    >>> fits = BackgroundFit()
    >>> info = {"model_train_loss": float("nan"), "model_train_time_s": float("nan")}
    >>> fits.submit(lambda: 0.25, info)
    >>> fits.in_flight
    True
    >>> fits.join().loss, info["model_train_loss"]
    (0.25, 0.25)
    >>> fits.join() is None     # nothing in flight
    True
    >>> fits.close()
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, NamedTuple

import torch

__all__ = ["BackgroundFit", "ModelFit"]


class ModelFit(NamedTuple):
    """One fit's result: its mean loss and the seconds it ran (on its own thread or in its
    own process)."""

    loss: float
    seconds: float

    def fill(self, info: dict[str, Any] | None) -> ModelFit:
        """Writes the result into a rollout's info dict (``model_train_loss``,
        ``model_train_time_s``; ``None``: nothing) and returns it."""
        if info is not None:
            info["model_train_loss"] = self.loss
            info["model_train_time_s"] = self.seconds
        return self


class BackgroundFit:
    """One fit of the dynamics model at a time, on a worker thread.

    :meth:`submit` starts a fit; :meth:`join` waits for it, writes its loss and seconds into
    the info dict given to :meth:`submit` (``model_train_loss``, ``model_train_time_s``) and
    returns them. An exception raised by the fit is raised again by :meth:`join`.

    A Ctrl-C (``KeyboardInterrupt``) while :meth:`join` waits leaves the fit in flight (its
    thread goes on changing the model): a later :meth:`join` waits for it and hands its
    result over, and :meth:`submit` refuses a new fit until then.
    """

    def __init__(self) -> None:
        self._executor: ThreadPoolExecutor | None = None
        self._future: Future[ModelFit] | None = None
        self._info: dict[str, Any] | None = None

    @property
    def in_flight(self) -> bool:
        """Whether a fit was submitted and not yet joined."""
        return self._future is not None

    def submit(self, fit: Callable[[], float], info: dict[str, Any]) -> None:
        """Starts ``fit()`` (returning the mean loss) on the worker thread; ``info`` gets its
        results when joined.

        Raises:
            RuntimeError: a fit is still in flight (join it first).
        """
        if self._future is not None:
            raise RuntimeError("a model fit is already in flight; join() it first")
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pome-fit")
        self._info = info
        self._future = self._executor.submit(_timed, fit)

    def fit(self, trainer: Any, rollout: Any, info: dict[str, Any]) -> None:
        """Starts ``trainer.fit`` of a copy of ``rollout`` (a
        :class:`~wrappers.pome_data.Rollout`: the caller may refill its buffers meanwhile), as
        :meth:`submit`; the same call as :meth:`wrappers.process_fit.ProcessFit.fit`."""
        copy = rollout.clone()
        self.submit(lambda: trainer.fit(copy), info)

    def join(self) -> ModelFit | None:
        """Waits for the fit in flight and returns its result (``None``: none in flight).
        Interrupted while it waits, the fit stays in flight."""
        future, info = self._future, self._info
        if future is None:
            return None
        try:
            fitted = future.result()
        except BaseException as exc:
            if future.done() and future.exception() is exc:  # the fit's own error: it is over
                self._future = self._info = None
            raise
        self._future = self._info = None
        return fitted.fill(info)

    def close(self) -> None:
        """Joins the fit in flight (its exception, if any, is raised) and stops the thread;
        interrupted while it waits, it leaves both as they are (close again to finish)."""
        try:
            self.join()
        finally:
            if self._future is None and self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None


def _timed(fit: Callable[[], float]) -> ModelFit:
    torch.get_num_threads()  # this thread's intra-op threads from the process's setting
    started = time.perf_counter()
    loss = float(fit())
    return ModelFit(loss, time.perf_counter() - started)
