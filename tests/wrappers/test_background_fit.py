"""``model_fit="background"`` and ``"process"``: the dynamics model's fit on its own thread or
in its own process gives the inline path's numbers, hands its results over when joined, and
keeps a setting changed meanwhile for the next fit."""

from __future__ import annotations

import copy
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from wrappers import PomeVectorWrapper
from wrappers.background_fit import BackgroundFit
from wrappers.pome_data import Rollout
from wrappers.process_fit import ProcessFit

NUM_STEPS = 16
NUM_ENVS = 4
DEFERRED = pytest.mark.parametrize("mode", ["background", "process"])


def _wrapper(model_fit: str, **kwargs: Any) -> PomeVectorWrapper:
    envs = gym.make_vec("CartPole-v1", num_envs=NUM_ENVS, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    # A critic that is not constant, so that the bonus depends on the model's predictions.
    weights = torch.tensor([0.3, -0.2, 0.5, 0.1])
    return PomeVectorWrapper(envs, lambda obs: obs.float() @ weights, num_steps=NUM_STEPS,
                             seed=0, model_fit=model_fit, model_lr=1e-2, **kwargs)


def _rollouts(
    wrapper: PomeVectorWrapper, count: int, between: Any = None
) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    wrapper.reset(seed=0)
    infos = []
    for r in range(count):
        for _ in range(NUM_STEPS):
            _, _, _, _, info = wrapper.step(rng.integers(0, 2, NUM_ENVS))
        infos.append(info["pome"])
        if between is not None:
            between(wrapper, r)
    return infos


def _params(wrapper: PomeVectorWrapper) -> list[torch.Tensor]:
    assert wrapper.dynamics_model is not None
    return [p.detach().clone() for p in wrapper.dynamics_model.parameters()]


@DEFERRED
def test_a_deferred_fit_gives_the_inline_numbers(mode: str) -> None:
    inline, background = _wrapper("inline"), _wrapper(mode)
    try:
        want = _rollouts(inline, 4)
        got = _rollouts(background, 4)
        background.wait_model_fit()
        for a, b in zip(want, got, strict=True):
            for key in ("advantages", "returns", "bonuses", "discrepancies"):
                np.testing.assert_array_equal(a[key], b[key])
            assert a["model_loss"] == b["model_loss"]
            assert a["model_train_loss"] == b["model_train_loss"]  # filled in by the join
            assert b["model_train_time_s"] > 0
        for p, q in zip(_params(inline), _params(background), strict=True):
            assert torch.equal(p, q)
        assert inline.state_dict()["generator"].equal(background.state_dict()["generator"])
    finally:
        inline.close()
        background.close()


@DEFERRED
def test_results_arrive_in_the_same_info_when_joined(mode: str) -> None:
    wrapper = _wrapper(mode)
    try:
        (info,) = _rollouts(wrapper, 1)
        assert np.isnan(info["model_train_loss"]) or wrapper._fits.in_flight
        result = wrapper.wait_model_fit()
        assert result is not None and np.isfinite(result.loss) and result.loss > 0
        assert info["model_train_loss"] == result.loss
        assert info["model_train_time_s"] == result.seconds
        assert wrapper.wait_model_fit() is None  # nothing in flight any more
    finally:
        wrapper.close()


@DEFERRED
def test_a_setting_changed_during_a_fit_applies_to_the_next_one(mode: str) -> None:
    """The fit in flight keeps the learning rate it started with, as inline, where the new
    rate is set after the fit."""

    def anneal(wrapper: PomeVectorWrapper, r: int) -> None:
        wrapper.model_lr = 1e-2 / (r + 2)
        wrapper.model_epochs = 1 + r % 2
        assert wrapper.model_lr == 1e-2 / (r + 2)  # read back as set, even while pending

    inline, background = _wrapper("inline"), _wrapper(mode)
    try:
        want = _rollouts(inline, 3, anneal)
        got = _rollouts(background, 3, anneal)
        background.wait_model_fit()
        for a, b in zip(want, got, strict=True):
            np.testing.assert_array_equal(a["advantages"], b["advantages"])
            assert a["model_train_loss"] == b["model_train_loss"]
        for p, q in zip(_params(inline), _params(background), strict=True):
            assert torch.equal(p, q)
        assert background.trainer is not None and background.trainer.lr == 1e-2 / 4
    finally:
        inline.close()
        background.close()


@DEFERRED
def test_the_checkpoint_holds_the_fitted_model(mode: str) -> None:
    inline, background = _wrapper("inline"), _wrapper(mode)
    try:
        _rollouts(inline, 2)
        _rollouts(background, 2)
        want, got = inline.state_dict(), background.state_dict()  # joins the fit
        assert not background._fits.in_flight
        for name, tensor in want["dynamics_model"].items():
            assert torch.equal(tensor, got["dynamics_model"][name]), name
        assert str(want["model_optimizer"]) == str(got["model_optimizer"])
    finally:
        inline.close()
        background.close()


@DEFERRED
def test_a_checkpoint_loaded_between_fits_is_where_the_next_fit_starts(mode: str) -> None:
    """A checkpoint restored into the wrapper while a fit is in flight is where the next fit
    starts, as inline (the process's worker fits from the state it is sent)."""
    source = _wrapper("inline")
    try:
        _rollouts(source, 2)
        state = source.state_dict()
    finally:
        source.close()

    def restore(wrapper: PomeVectorWrapper, r: int) -> None:
        if r == 0:  # a copy: Adam's loaded moments alias the dict's tensors
            wrapper.load_state_dict(copy.deepcopy(state))

    inline, process = _wrapper("inline"), _wrapper(mode)
    try:
        want = _rollouts(inline, 3, restore)
        got = _rollouts(process, 3, restore)
        process.wait_model_fit()
        for a, b in zip(want, got, strict=True):
            np.testing.assert_array_equal(a["advantages"], b["advantages"])
        for p, q in zip(_params(inline), _params(process), strict=True):
            assert torch.equal(p, q)
    finally:
        inline.close()
        process.close()


@pytest.fixture
def in_process() -> Iterator[tuple[PomeVectorWrapper, ProcessFit]]:
    """A ``model_fit="process"`` wrapper after one rollout (its fit in flight), and its
    :class:`ProcessFit`; closed after the test."""
    wrapper = _wrapper("process")
    try:
        _rollouts(wrapper, 1)
        fits = wrapper._fits.runner
        assert isinstance(fits, ProcessFit)
        yield wrapper, fits
    finally:
        wrapper.close()


def test_the_fit_runs_in_its_own_process_and_close_stops_it(
    in_process: tuple[PomeVectorWrapper, ProcessFit],
) -> None:
    wrapper, fits = in_process
    pid = fits.pid
    assert pid is not None and pid != os.getpid()
    os.kill(pid, signal.SIGINT)  # a Ctrl-C reaches the worker too: it goes on
    assert wrapper.wait_model_fit() is not None
    _rollouts(wrapper, 1)
    assert fits.pid == pid  # one worker for every fit
    wrapper.close()
    assert fits.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_a_failing_fit_in_the_process_raises_at_the_join() -> None:
    wrapper = _wrapper("process")
    assert wrapper.trainer is not None
    wrapper.trainer.obs_scale = "not a number"  # type: ignore[assignment]
    try:
        _rollouts(wrapper, 1)
        with pytest.raises(ValueError, match="not a number"):
            wrapper.wait_model_fit()
    finally:
        wrapper.close()


def test_a_process_that_dies_is_an_error_at_the_join(
    in_process: tuple[PomeVectorWrapper, ProcessFit],
) -> None:
    wrapper, fits = in_process
    assert fits.pid is not None
    os.kill(fits.pid, signal.SIGKILL)
    with pytest.raises(RuntimeError, match="model-fit process died"):
        wrapper.wait_model_fit()


def test_a_model_that_cannot_be_pickled_is_refused_by_the_process_fit() -> None:
    class Local(torch.nn.Module):  # a class inside a function: pickle cannot name it
        def __init__(self) -> None:
            super().__init__()
            self.layer = torch.nn.Linear(2, 2)

    from wrappers.model_trainer import DynamicsModelTrainer

    fits = ProcessFit()
    rollout = Rollout(obs=torch.zeros(2, 1, 2), actions=torch.zeros(2, 1, dtype=torch.long),
                      rewards=torch.zeros(2, 1), next_obs=torch.zeros(2, 1, 2),
                      terminated=torch.zeros(2, 1), truncated=torch.zeros(2, 1),
                      valid=torch.ones(2, 1), values=torch.zeros(2, 1))
    with pytest.raises(TypeError, match="cannot be pickled"):
        fits.fit(DynamicsModelTrainer(Local()), rollout, {})
    assert not fits.in_flight and fits.pid is None
    fits.close()


def test_the_fit_runs_on_its_own_thread_and_close_stops_it() -> None:
    wrapper = _wrapper("background")
    seen: list[str] = []
    assert wrapper.trainer is not None
    fit = wrapper.trainer.fit

    def spy(rollout: Rollout) -> float:
        seen.append(threading.current_thread().name)
        return fit(rollout)

    wrapper.trainer.fit = spy  # type: ignore[method-assign]
    _rollouts(wrapper, 2)
    wrapper.close()
    assert len(seen) == 2 and all(name.startswith("pome-fit") for name in seen)
    assert not any(t.name.startswith("pome-fit") for t in threading.enumerate())


def test_the_fit_reads_a_copy_of_the_rollout() -> None:
    """The recorder refills its buffers while the fit runs: the fit must not see them."""
    wrapper = _wrapper("background")
    assert wrapper.trainer is not None
    fit, seen = wrapper.trainer.fit, []

    def spy(rollout: Rollout) -> float:
        seen.append(rollout)
        return fit(rollout)

    wrapper.trainer.fit = spy  # type: ignore[method-assign]
    try:
        _rollouts(wrapper, 1)
        wrapper.wait_model_fit()
        recorder = wrapper._recorder
        assert not np.shares_memory(seen[0].obs.numpy(), recorder.obs)
        assert not np.shares_memory(seen[0].actions.numpy(), recorder.actions)
    finally:
        wrapper.close()


def test_a_failing_fit_raises_at_the_join() -> None:
    wrapper = _wrapper("background")
    assert wrapper.trainer is not None

    def broken(rollout: Rollout) -> float:
        raise FloatingPointError("the model's loss is not finite")

    wrapper.trainer.fit = broken  # type: ignore[method-assign]
    _rollouts(wrapper, 1)
    with pytest.raises(FloatingPointError, match="not finite"):
        wrapper.wait_model_fit()
    wrapper.close()


def test_model_fit_is_checked() -> None:
    with pytest.raises(ValueError, match=r"model_fit.*process"):
        _wrapper("thread")
    with pytest.raises(ValueError, match=r"model_fit='process'.*device is meta"):
        _wrapper("process", device="meta")


def test_background_fit_alone() -> None:
    fits = BackgroundFit()
    info: dict[str, float] = {}
    fits.submit(lambda: 2.0, info)
    with pytest.raises(RuntimeError, match="already in flight"):
        fits.submit(lambda: 3.0, {})
    result = fits.join()
    assert result is not None and result.loss == 2.0 and info["model_train_loss"] == 2.0
    fits.close()


def test_rollout_clone_shares_no_memory() -> None:
    obs = torch.zeros(3, 2, 4)
    rollout = Rollout(obs=obs[:2], actions=torch.zeros(2, 2, dtype=torch.long),
                      rewards=torch.ones(2, 2), next_obs=obs[1:], terminated=torch.zeros(2, 2,
                      dtype=torch.bool), truncated=torch.zeros(2, 2, dtype=torch.bool),
                      valid=torch.ones(2, 2, dtype=torch.bool), values=torch.zeros(2, 2))
    copy = rollout.clone()
    obs.fill_(7.0)
    assert copy.obs.eq(0).all() and copy.next_obs.eq(0).all() and copy.forced is None


def test_rollout_clone_keeps_next_obs_a_view_of_obs() -> None:
    """The recorder's ``next_obs`` views the rows of ``obs`` after the first: the clone copies
    those rows once (an Atari rollout's frames are tens of MB), into a storage of its own."""
    rows = torch.arange(3 * 2 * 4, dtype=torch.float32).reshape(3, 2, 4)
    step = torch.zeros(2, 2)
    rollout = Rollout(obs=rows[:2], actions=torch.zeros(2, 2, dtype=torch.long),
                      rewards=step, next_obs=rows[1:], terminated=step.bool(),
                      truncated=step.bool(), valid=step.bool(), values=step.clone())
    copy = rollout.clone()
    assert torch.equal(copy.obs, rollout.obs) and torch.equal(copy.next_obs, rollout.next_obs)
    storage = copy.obs.untyped_storage()
    assert copy.next_obs.untyped_storage().data_ptr() == storage.data_ptr()
    assert storage.nbytes() == rows.numel() * rows.element_size()  # the rows once
    assert storage.data_ptr() != rows.untyped_storage().data_ptr()
    assert copy.rewards.untyped_storage().data_ptr() != copy.values.untyped_storage().data_ptr()
    copy.next_obs[0].fill_(-1.0)  # one storage: obs's second row is next_obs's first
    assert copy.obs[1].eq(-1).all() and not rows.eq(-1).any()

