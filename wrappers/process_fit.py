"""The dynamics model's fit in a process of its own: :class:`ProcessFit`.

A thread hides a fit only where the fit's kernels release Python's GIL. An MLP model's fit is
mostly per-operator overhead, which holds it, so a fit on a thread and the learner take
turns. :class:`ProcessFit` runs the fit in a worker process instead, with an interpreter of
its own.

Each :meth:`ProcessFit.fit` sends the worker three things:

- the trainer's whole state: the model's weights, Adam's moments, the learning rate and the
  shuffling generator;
- its settings;
- a copy of the rollout.

The worker restores that state into its own copy of the trainer, fits it to the rollout and
sends the new state back. :meth:`ProcessFit.join` loads that state into the caller's trainer.
So the caller's model, optimizer and generator end where an inline fit would have left them:
the same fit of the same data in the same order, on the same number of torch threads. A
setting or checkpoint the caller changes between fits reaches the worker with the next fit.

Messages are plain data serialised with :func:`torch.save` and read back with
``torch.load(weights_only=True)``. Only the model's module is pickled, once, from this process
to its own worker when the worker is built.

The worker is started with ``spawn``, as torch's ``DataLoader`` workers can be: it imports the
caller's main module again (without running its ``if __name__ == "__main__":`` block), so a
script that uses ``model_fit="process"`` keeps its entry point under that guard, and the
model's class must be importable (defined at a module's top level).

Example:

    >>> import torch
    >>> from wrappers.model_trainer import DynamicsModelTrainer
    >>> from wrappers.pome_data import Rollout
    >>> from wrappers.models import VectorDynamicsModel
    >>> model = VectorDynamicsModel(3, 2, discrete_actions=True, hidden_size=8)
    >>> trainer = DynamicsModelTrainer(model, seed=0)
    >>> k, n = 4, 2
    >>> rollout = Rollout(
    ...     obs=torch.zeros(k, n, 3), actions=torch.zeros(k, n, dtype=torch.long),
    ...     rewards=torch.ones(k, n), next_obs=torch.ones(k, n, 3),
    ...     terminated=torch.zeros(k, n), truncated=torch.zeros(k, n),
    ...     values=torch.zeros(k, n), valid=torch.ones(k, n))
    >>> fits = ProcessFit()
    >>> info = {}
    >>> fits.fit(trainer, rollout, info)
    >>> result = fits.join()
    >>> result.loss == info["model_train_loss"] > 0
    True
    >>> fits.close()
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import pickle
import signal
import threading
import time
import traceback
from collections.abc import Iterator
from dataclasses import fields
from multiprocessing.connection import Connection
from typing import Any

import torch

from wrappers.background_fit import ModelFit
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.pome_data import Rollout

__all__ = ["FitWorkerDied", "ProcessFit"]

SETTINGS = ("epochs", "minibatches", "loss_coef", "max_grad_norm", "autocast_dtype",
            "obs_scale", "objective")
"""The trainer's settings sent with each fit (the learning rate is in its state)."""


class FitWorkerDied(RuntimeError):
    """The model-fit worker process ended (killed, out of memory) with a fit in flight or
    being sent: the fit is lost."""


class ProcessFit:
    """One fit of the dynamics model at a time, in a worker process (started on the first
    :meth:`fit`, with ``spawn``).

    :meth:`fit` starts a fit; :meth:`join` waits for it, loads the fitted state into the
    trainer given to :meth:`fit`, writes its loss and seconds into the info dict given to
    :meth:`fit` (``model_train_loss``, ``model_train_time_s``) and returns them.

    A fit that raises in the worker is raised again by :meth:`join` when the exception can be
    pickled, else as a :class:`RuntimeError` that carries the worker's traceback. A worker
    that dies is a :class:`FitWorkerDied` at the join (or at the next :meth:`fit`); the fit
    is lost, and the next :meth:`fit` starts a new worker.

    A Ctrl-C (``KeyboardInterrupt``) while :meth:`join` waits leaves the fit in flight: a
    later :meth:`join` (or :meth:`close`) completes it and loads it into the trainer, and
    :meth:`fit` refuses a new one until then. Once the reply has arrived, the join reads and
    loads it with SIGINT held back, and the signal is delivered after it. A Ctrl-C while
    :meth:`fit` sends the rollout stops the worker (its message is cut off): no fit is in
    flight, and the next :meth:`fit` starts a new worker.

    The worker ignores SIGINT (the caller decides when to stop) and exits when its pipe
    closes. It is started with SIGINT blocked in this thread, which it inherits until it has
    set its handler; a Ctrl-C while it starts reaches this process once the start has
    returned, and :meth:`fit` then stops the new worker (it has no model yet) and raises it.

    Args:
        threads: the worker's torch intra-op threads; ``None``: this process's count at the
            first :meth:`fit`.
    """

    def __init__(self, *, threads: int | None = None) -> None:
        self.threads = threads
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._trainer: DynamicsModelTrainer | None = None
        self._info: dict[str, Any] | None = None

    @property
    def in_flight(self) -> bool:
        """Whether a fit was submitted and not yet joined."""
        return self._trainer is not None

    @property
    def pid(self) -> int | None:
        """The worker's process id (``None`` before the first fit and after :meth:`close`)."""
        return None if self._process is None else self._process.pid

    def fit(
        self, trainer: DynamicsModelTrainer, rollout: Rollout, info: dict[str, Any]
    ) -> None:
        """Sends the trainer's state and the rollout to the worker, which fits a copy of the
        trainer; ``info`` gets the results when joined.

        The rollout is serialised before this returns; the caller may refill its buffers at
        once.

        Raises:
            RuntimeError: a fit is still in flight (join it first).
            FitWorkerDied: the worker has died.
            TypeError: the worker cannot be built: the model cannot be pickled (a model
                class defined inside a function, for example).
        """
        if self._trainer is not None:
            raise RuntimeError("a model fit is already in flight; join() it first")
        conn = self._connection(trainer)
        data = _dump({
            "state": trainer.state_dict(),
            "settings": {name: getattr(trainer, name) for name in SETTINGS},
            "rollout": {f.name: getattr(rollout, f.name) for f in fields(rollout)},
        })
        self._trainer, self._info = trainer, info  # in flight once the message is sent
        try:
            conn.send_bytes(data)
        except (BrokenPipeError, ConnectionResetError, EOFError) as exc:
            message = self._died()
            self._stop()
            raise FitWorkerDied(message) from exc
        except BaseException:  # interrupted mid-message: the worker's stream is cut
            self._stop(kill=True)
            raise

    def join(self) -> ModelFit | None:
        """Waits for the fit in flight, loads its state into the trainer and returns its
        result (``None``: none in flight). Interrupted while it waits, the fit stays in
        flight.

        Raises:
            FitWorkerDied: the worker died before it replied.
        """
        trainer, info, conn = self._trainer, self._info, self._conn
        if trainer is None or conn is None:
            return None
        conn.poll(None)  # the wait: a Ctrl-C here leaves the reply unread, the fit in flight
        with _sigint_deferred():  # the reply is read and loaded whole, or not at all
            try:
                reply = _load(conn.recv_bytes())
            except (EOFError, ConnectionResetError, OSError) as exc:
                message = self._died()
                self._stop()
                raise FitWorkerDied(message) from exc
            self._trainer = self._info = None
            if "error" not in reply:
                trainer.load_state_dict(reply["state"])
        if "error" in reply:
            error = reply["error"]
            try:
                exc = pickle.loads(error["pickled"]) if error["pickled"] else None
            except Exception:
                exc = None
            if isinstance(exc, BaseException):
                raise exc
            raise RuntimeError(f"the model's fit failed in its process:\n{error['traceback']}")
        return ModelFit(float(reply["loss"]), float(reply["seconds"])).fill(info)

    def close(self) -> None:
        """Joins the fit in flight (its exception, if any, is raised) and stops the worker;
        interrupted while it waits, it leaves both as they are (close again to finish)."""
        try:
            self.join()
        finally:
            if self._trainer is None:
                self._stop()

    # ------------------------------------------------------------------ the worker
    def _connection(self, trainer: DynamicsModelTrainer) -> Connection:
        """The pipe to the worker, which is started on first use with the trainer's model
        and its fixed arguments."""
        if self._conn is not None:
            return self._conn
        build = {"model": trainer.model, "compile_mode": trainer.compile_mode}
        try:
            payload = pickle.dumps(build)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise TypeError(
                f"model_fit='process' sends the dynamics model to a worker process, and it "
                f"cannot be pickled ({exc}); use model_fit='inline' or 'background'"
            ) from None
        context = multiprocessing.get_context("spawn")
        ours, theirs = context.Pipe()
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        process = context.Process(
            target=_serve, args=(theirs, threads), name="pome-fit", daemon=True
        )
        try:
            with _sigint_deferred():  # a Ctrl-C while the worker starts: delivered after it
                process.start()
                theirs.close()
                self._process, self._conn = process, ours
            ours.send_bytes(payload)
        except (BrokenPipeError, ConnectionResetError) as exc:
            message = self._died()
            self._stop()
            raise FitWorkerDied(message) from exc
        except BaseException:  # interrupted before the worker has its model: it is stopped
            self._stop(kill=True)
            raise
        return ours

    def _stop(self, *, kill: bool = False) -> None:
        """Closes the pipe, which ends the worker, and waits for it (``kill``: kills it
        first). A fit in flight is dropped."""
        conn, process = self._conn, self._process
        self._conn = self._process = None
        self._trainer = self._info = None
        if conn is not None:
            conn.close()  # the worker's recv ends: it exits
        if process is not None:
            if kill:
                process.kill()
            process.join(timeout=30)
            if process.is_alive():
                process.kill()
                process.join()

    def _died(self) -> str:
        process = self._process
        if process is not None:
            process.join(timeout=5)
        code = None if process is None else process.exitcode
        return f"the model-fit process died (exit code {code})"


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """SIGINT held back for the block and delivered after it, to the handler of before (from
    the main thread, where Python runs its handlers; elsewhere the block runs as it is).

    The signal is blocked in this thread, so a process started meanwhile inherits it blocked;
    one that reaches another thread of this process meanwhile is noted by a handler of the
    block's and raised again after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    noted: list[int] = []
    if previous is not None:  # None: a handler not set from Python, which cannot be restored
        signal.signal(signal.SIGINT, lambda signum, frame: noted.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # one held back arrives: noted
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        if noted:
            signal.raise_signal(signal.SIGINT)


def _dump(obj: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _load(data: bytes) -> Any:
    return torch.load(io.BytesIO(data), weights_only=True)


def _serve(conn: Connection, threads: int) -> None:
    """The worker: builds the trainer from the first message, then fits one rollout per
    message until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C held back since the start is dropped
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    torch.set_num_threads(threads)
    try:
        build = pickle.loads(conn.recv_bytes())
    except EOFError:
        return
    trainer = DynamicsModelTrainer(build["model"], compile_mode=build["compile_mode"])
    while True:
        try:
            message = _load(conn.recv_bytes())
        except EOFError:
            return
        try:
            trainer.load_state_dict(message["state"])
            for name, value in message["settings"].items():
                setattr(trainer, name, value)
            rollout = Rollout(**message["rollout"])
            started = time.perf_counter()
            loss = float(trainer.fit(rollout))
            reply = {"loss": loss, "seconds": time.perf_counter() - started,
                     "state": trainer.state_dict()}
        except Exception as exc:  # sent back, raised at the caller's join
            try:
                pickled = pickle.dumps(exc)
            except Exception:
                pickled = b""
            reply = {"error": {"pickled": pickled, "traceback": traceback.format_exc()}}
        try:
            conn.send_bytes(_dump(reply))
        except (BrokenPipeError, ConnectionResetError):
            return
