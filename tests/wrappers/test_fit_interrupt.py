"""A deferred fit interrupted or lost: a Ctrl-C while a join waits leaves the fit in flight
(a later join completes it, so the model ends where inline fits leave it), a Ctrl-C while the
worker starts is delivered after the start, and a worker that dies is a
:class:`~wrappers.process_fit.FitWorkerDied` (one line from ``pome run``)."""

from __future__ import annotations

import concurrent.futures
import multiprocessing.context
import os
import signal
import threading
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from pome_cli.learning import learner as learner_mod
from tests.helpers import generous, pome_in_process
from wrappers import PomeVectorWrapper
from wrappers.background_fit import BackgroundFit
from wrappers.model_trainer import DynamicsModelTrainer
from wrappers.models import VectorDynamicsModel
from wrappers.pome_data import Rollout
from wrappers.process_fit import FitWorkerDied, ProcessFit

K, N, OBS = 32, 4, 3


def _trainer() -> DynamicsModelTrainer:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = VectorDynamicsModel(OBS, 2, discrete_actions=True, hidden_size=16)
    return DynamicsModelTrainer(model, seed=0, lr=1e-2)


def _rollout(seed: int) -> Rollout:
    g = torch.Generator().manual_seed(seed)
    return Rollout(
        obs=torch.randn(K, N, OBS, generator=g), actions=torch.randint(0, 2, (K, N), generator=g),
        rewards=torch.randn(K, N, generator=g), next_obs=torch.randn(K, N, OBS, generator=g),
        terminated=torch.zeros(K, N, dtype=torch.bool),
        truncated=torch.zeros(K, N, dtype=torch.bool), values=torch.zeros(K, N),
        valid=torch.ones(K, N, dtype=torch.bool))


def _inline(*rollouts: Rollout) -> DynamicsModelTrainer:
    trainer = _trainer()
    for rollout in rollouts:
        trainer.fit(rollout)
    return trainer


def _assert_same(a: DynamicsModelTrainer, b: DynamicsModelTrainer) -> None:
    for p, q in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(p, q)
    assert str(a.optimizer.state_dict()) == str(b.optimizer.state_dict())
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


def _once(real: Callable[..., Any], before: Callable[[], None]) -> Callable[..., Any]:
    """``real``, with ``before()`` run first on its first call only."""
    calls = []

    def patched(*args: Any, **kwargs: Any) -> Any:
        if not calls:
            calls.append(1)
            before()
        return real(*args, **kwargs)

    return patched


def _interrupt() -> None:
    raise KeyboardInterrupt


def _sigint() -> None:
    os.kill(os.getpid(), signal.SIGINT)


def _after_an_interrupted_join(fits: ProcessFit, trainer: DynamicsModelTrainer) -> None:
    """The fit of rollout 1 is in flight after its join was interrupted: a new fit is
    refused, the next join completes it, and a fit of rollout 2 then follows it as inline."""
    assert fits.in_flight
    with pytest.raises(RuntimeError, match="already in flight"):
        fits.fit(trainer, _rollout(2), {})
    info: dict[str, Any] = {}
    assert fits.join() is not None
    fits.fit(trainer, _rollout(2), info)
    result = fits.join()
    assert result is not None and info["model_train_loss"] == result.loss
    _assert_same(trainer, _inline(_rollout(1), _rollout(2)))


@pytest.fixture(scope="module")
def worker() -> Iterator[ProcessFit]:
    """One :class:`ProcessFit` for the tests that keep its worker (a worker's start is most
    of such a test's time); each test starts with nothing in flight."""
    fits = ProcessFit(threads=1)
    try:
        yield fits
    finally:
        fits.close()


@pytest.mark.parametrize("where", ["poll", "recv_bytes"])
def test_a_process_join_interrupted_while_it_waits_leaves_the_fit_in_flight(
    monkeypatch: pytest.MonkeyPatch, worker: ProcessFit, where: str
) -> None:
    """A Ctrl-C in the wait (a real SIGINT before the reply is polled for) or as the reply's
    read starts: the reply stays unread, and a later join loads it."""
    trainer = _trainer()
    worker.fit(trainer, _rollout(1), {})
    before = _sigint if where == "poll" else _interrupt
    with monkeypatch.context() as patch:
        patch.setattr(Connection, where, _once(getattr(Connection, where), before))
        with pytest.raises(KeyboardInterrupt):
            worker.join()
    _after_an_interrupted_join(worker, trainer)


def test_a_sigint_while_the_reply_is_read_arrives_after_it_is_loaded(
    monkeypatch: pytest.MonkeyPatch, worker: ProcessFit
) -> None:
    trainer = _trainer()
    worker.fit(trainer, _rollout(1), {})
    with monkeypatch.context() as patch:
        patch.setattr(Connection, "recv_bytes", _once(Connection.recv_bytes, _sigint))
        with pytest.raises(KeyboardInterrupt):
            worker.join()
    in_flight = worker.in_flight
    worker.join()
    assert not in_flight  # the reply was read whole and loaded before the signal arrived
    _assert_same(trainer, _inline(_rollout(1)))


def test_an_interrupted_close_leaves_the_fit_to_the_next_close(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fits, trainer = ProcessFit(threads=1), _trainer()
    try:
        fits.fit(trainer, _rollout(1), {})
        monkeypatch.setattr(Connection, "poll", _once(Connection.poll, _interrupt))
        with pytest.raises(KeyboardInterrupt):
            fits.close()
        monkeypatch.undo()
        assert fits.in_flight and fits.pid is not None
    finally:
        fits.close()
    assert fits.pid is None
    _assert_same(trainer, _inline(_rollout(1)))


def test_a_thread_join_interrupted_while_it_waits_waits_for_the_fit_next_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The thread goes on changing the model after the interrupt: the next join waits for it,
    so nothing reads the model half fitted."""
    fits, release, model = BackgroundFit(), threading.Event(), []

    def fit() -> float:
        release.wait(timeout=generous(60))
        model.append("fitted")
        return 0.5

    fits.submit(fit, {})
    monkeypatch.setattr(concurrent.futures.Future, "result",
                        _once(concurrent.futures.Future.result, _interrupt))
    with pytest.raises(KeyboardInterrupt):
        fits.join()
    monkeypatch.undo()
    assert fits.in_flight
    with pytest.raises(RuntimeError, match="already in flight"):
        fits.submit(lambda: 0.0, {})
    threading.Timer(0.2, release.set).start()
    result = fits.join()
    assert result is not None and result.loss == 0.5 and model == ["fitted"]
    fits.close()


def _cartpole(model_fit: str) -> PomeVectorWrapper:
    envs = gym.make_vec("CartPole-v1", num_envs=N, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    weights = torch.tensor([0.3, -0.2, 0.5, 0.1])
    return PomeVectorWrapper(envs, lambda obs: obs.float() @ weights, num_steps=16, seed=0,
                             model_fit=model_fit, model_lr=1e-2)


def _one_rollout(wrapper: PomeVectorWrapper) -> None:
    rng = np.random.default_rng(0)
    wrapper.reset(seed=0)
    for _ in range(16):
        wrapper.step(rng.integers(0, 2, N))


def test_the_checkpoint_after_an_interrupted_thread_join_holds_the_fitted_model(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    inline, background = _cartpole("inline"), _cartpole("background")
    assert background.trainer is not None
    release, fit = threading.Event(), background.trainer.fit

    def gated(rollout: Rollout) -> float:
        release.wait(timeout=generous(60))
        return fit(rollout)

    background.trainer.fit = gated  # type: ignore[method-assign]
    try:
        _one_rollout(inline)
        _one_rollout(background)
        background.model_lr = 1e-3  # pending: for the next fit
        monkeypatch.setattr(concurrent.futures.Future, "result",
                            _once(concurrent.futures.Future.result, _interrupt))
        with pytest.raises(KeyboardInterrupt):
            background.wait_model_fit()
        monkeypatch.undo()
        assert background.model_lr == 1e-3 and background.trainer.lr == 1e-2  # still pending
        threading.Timer(0.2, release.set).start()
        want, got = inline.state_dict(), background.state_dict()  # waits for the thread
        for name, tensor in want["dynamics_model"].items():
            assert torch.equal(tensor, got["dynamics_model"][name]), name
        assert background.trainer.lr == 1e-3
    finally:
        release.set()
        inline.close()
        background.close()


def test_a_sigint_while_the_worker_starts_is_delivered_after_the_start(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The signal is blocked while the worker starts (it inherits the mask, not a handler that
    drops the signal) and raised once the start has returned; the half-built worker is
    stopped, and the next fit starts another."""
    seen: dict[str, bool] = {}
    real_start = multiprocessing.context.SpawnProcess.start

    def start(self: Any) -> None:
        seen["blocked"] = signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
        _sigint()
        real_start(self)
        seen["returned"] = True

    handler = signal.getsignal(signal.SIGINT)
    fits, trainer = ProcessFit(threads=1), _trainer()
    try:
        monkeypatch.setattr(multiprocessing.context.SpawnProcess, "start", start)
        with pytest.raises(KeyboardInterrupt):
            fits.fit(trainer, _rollout(1), {})
        monkeypatch.undo()
        assert seen == {"blocked": True, "returned": True}
        assert signal.getsignal(signal.SIGINT) is handler
        assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])
        assert not fits.in_flight and fits.pid is None
        fits.fit(trainer, _rollout(1), {})
        assert fits.join() is not None
        _assert_same(trainer, _inline(_rollout(1)))
    finally:
        fits.close()


def test_a_worker_killed_mid_fit_is_fit_worker_died_and_the_next_fit_starts_another() -> None:
    fits, trainer = ProcessFit(threads=1), _trainer()
    try:
        fits.fit(trainer, _rollout(1), {})
        pid = fits.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(FitWorkerDied, match=r"model-fit process died \(exit code -9\)"):
            fits.join()
        assert issubclass(FitWorkerDied, RuntimeError)
        assert not fits.in_flight and fits.pid is None
        fits.fit(trainer, _rollout(2), {})
        assert fits.join() is not None and fits.pid not in (None, pid)
        _assert_same(trainer, _inline(_rollout(2)))
    finally:
        fits.close()


def test_pome_run_says_in_one_line_that_the_fit_process_died(
    monkeypatch: pytest.MonkeyPatch, one_thread: None, tmp_path: Path
) -> None:
    monkeypatch.setattr(learner_mod, "cpu_cores", lambda: 2)
    real_join = ProcessFit.join

    def join(self: ProcessFit) -> Any:
        if self.pid is not None:
            os.kill(self.pid, signal.SIGKILL)  # killed mid-fit (OOM, a stray kill)
        return real_join(self)

    monkeypatch.setattr(ProcessFit, "join", join)
    run_dir = tmp_path / "run"
    code, _, err = pome_in_process(
        "run", "--preset", "cartpole-pome", "--run-dir", str(run_dir), "--total-timesteps",
        "96", "env.num_envs=2", "ppo.num_steps=16", "model_fit=process",
    )
    assert code == 1, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert "model-fit process died" in last
    assert f"pome run --resume {run_dir}" in last
