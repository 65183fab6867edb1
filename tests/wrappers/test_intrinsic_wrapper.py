"""The RND and ICM vector wrappers: ``info["intrinsic"]`` exactly at rollout ends under both
autoreset modes, the bonus of the networks and statistics as they were before the rollout,
stacking with :class:`PomeVectorWrapper` in either order without changing POME's numbers,
the checkpoint, the combined advantage, and the refusals."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from tests.toy_envs import MODES, ToyVectorEnv, alternating
from tests.wrappers.recording import assert_infos_equal, record_rollouts
from wrappers import PomeVectorWrapper, Rollout
from wrappers.intrinsic import (
    DiscountedReturnFilter,
    ICMVectorWrapper,
    RNDVectorWrapper,
    RunningMeanStd,
    UnsupportedObservationSpace,
    compute_icm,
    compute_rnd,
)

K = 4
LENGTHS = [3, 5]  # env 0: episodes of 3 (terminated, truncated, …), env 1: of 5
TIMING = ("bonus_time_s", "bonus_train_time_s", "wrapper_time_s", "model_train_time_s",
          "advantage_time_s")


def int_value_fn(obs: torch.Tensor) -> torch.Tensor:
    return 0.5 * obs[:, 0] - 0.25 * obs[:, 1] + 0.1


def value_fn(obs: torch.Tensor) -> torch.Tensor:
    return 0.7 * obs[:, 0] - 0.4 * obs[:, 1] + 0.1


def actions(step: int, num_envs: int) -> np.ndarray:
    return np.array([(step + i) % 3 for i in range(num_envs)])


def toy(mode: str = "same_step_object") -> ToyVectorEnv:
    return ToyVectorEnv.affine(mode, alternating(LENGTHS))


def rnd(env: Any, **kwargs: Any) -> RNDVectorWrapper:
    options: dict[str, Any] = {"num_steps": K, "feature_dim": 8, "seed": 0,
                               "int_value_fn": int_value_fn, "int_gamma": 0.9,
                               "gae_lambda": 0.8, "minibatches": 2, "epochs": 2}
    return RNDVectorWrapper(env, **{**options, **kwargs})


def icm(env: Any, **kwargs: Any) -> ICMVectorWrapper:
    options: dict[str, Any] = {"num_steps": K, "feature_dim": 4, "seed": 0,
                               "int_value_fn": int_value_fn, "minibatches": 2, "epochs": 2}
    return ICMVectorWrapper(env, **{**options, **kwargs})


def pome(env: Any, **kwargs: Any) -> PomeVectorWrapper:
    return PomeVectorWrapper(env, value_fn, num_steps=K, seed=0, gamma=0.9, model_epochs=1,
                             **kwargs)


def step_all(envs: Any, steps: int) -> list[dict[str, Any]]:
    envs.reset(seed=0)
    return [envs.step(actions(t, envs.num_envs))[4] for t in range(steps)]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("make", [rnd, icm], ids=["rnd", "icm"])
def test_the_results_come_exactly_at_rollout_ends_from_the_networks_before_the_fit(mode, make):
    envs = make(toy(mode))
    snapshots: list[tuple[Any, ...]] = []
    finish = envs._finish_rollout

    def spy(info: Any) -> dict[str, Any]:
        stats = (copy.deepcopy(envs.networks), copy.deepcopy(envs.returns_filter),
                 copy.deepcopy(envs.returns_rms), copy.deepcopy(getattr(envs, "obs_rms", None)))
        snapshots.append(stats)
        return finish(info)

    envs._finish_rollout = spy  # type: ignore[method-assign]
    records, results, infos = record_rollouts(envs, 3, actions)
    ends = [t for t, info in enumerate(infos) if "intrinsic" in info]
    assert ends == [K - 1, 2 * K - 1, 3 * K - 1]
    assert all(infos[t]["_intrinsic"].all() for t in ends)
    for record, result, (networks, returns_filter, returns_rms, obs_rms) in zip(
            records, results, snapshots, strict=True):
        a = record.arrays()
        valid = a["valid"]
        if mode == "next_step":
            assert not valid.all()          # the reset steps are no transitions
        assert result["valid"].tolist() == valid.tolist()
        assert (result["raw_bonus"][~valid] == 0).all()
        rollout = Rollout(
            obs=torch.from_numpy(a["obs"]).float(), actions=torch.from_numpy(a["actions"]),
            rewards=torch.from_numpy(a["rewards"]).float(),
            next_obs=torch.from_numpy(a["next_obs"]).float(),
            terminated=torch.from_numpy(a["terminated"]),
            truncated=torch.from_numpy(a["truncated"]), valid=torch.from_numpy(valid),
            values=torch.zeros(valid.shape))
        if make is rnd:
            expected = compute_rnd(rollout, networks, obs_rms, returns_filter, returns_rms,
                                   int_value_fn=int_value_fn, int_gamma=0.9, gae_lambda=0.8)
        else:
            expected = compute_icm(rollout, networks, returns_filter, returns_rms,
                                   int_value_fn=int_value_fn)
        for key, value in expected.as_info().items():
            if key not in (*TIMING, "bonus_train_loss"):
                np.testing.assert_array_equal(result[key], value, err_msg=key)
        assert np.isfinite(result["bonus_train_loss"])


def test_the_fit_follows_the_bonus_and_rnds_statistics_merge_the_rollout():
    envs = rnd(toy())
    before = copy.deepcopy(envs.networks.state_dict())
    infos = step_all(envs, K)
    assert "intrinsic" in infos[-1]
    after = envs.networks.state_dict()
    assert not torch.equal(before["predictor.0.net.0.weight"], after["predictor.0.net.0.weight"])
    assert torch.equal(before["target.0.net.0.weight"], after["target.0.net.0.weight"])
    # K steps of 2 envs merged into the fresh statistics (count 1e-4)
    assert envs.obs_rms.count == pytest.approx(2 * K + 1e-4)


@pytest.mark.parametrize("make", [rnd, icm], ids=["rnd", "icm"])
def test_stepping_under_inference_mode_gives_the_same_numbers(make):
    plain = step_all(make(toy()), 2 * K)[-1]["intrinsic"]
    envs = make(toy())
    with torch.inference_mode():
        inside = step_all(envs, 2 * K)[-1]["intrinsic"]
    assert_infos_equal(inside, plain, skip=TIMING)


@pytest.mark.parametrize("mode", ["same_step_object", "next_step"])
def test_stacked_with_pome_in_either_order_each_keeps_its_own_numbers(mode):
    alone = step_all(pome(toy(mode)), 3 * K)
    rnd_alone = step_all(rnd(toy(mode)), 3 * K)
    outside = step_all(rnd(pome(toy(mode))), 3 * K)
    inside = step_all(pome(rnd(toy(mode))), 3 * K)
    for t in range(3 * K):
        for stacked in (outside, inside):
            assert ("pome" in stacked[t]) == ("pome" in alone[t])
            assert ("intrinsic" in stacked[t]) == ("intrinsic" in rnd_alone[t])
            if "pome" in alone[t]:
                assert_infos_equal(stacked[t]["pome"], alone[t]["pome"], skip=TIMING)
                assert_infos_equal(stacked[t]["intrinsic"], rnd_alone[t]["intrinsic"],
                                   skip=TIMING)


def test_with_int_coef_zero_the_combined_advantage_is_pomes_bit_for_bit():
    envs = rnd(pome(toy()), extrinsic_key="pome", ext_coef=1.0, int_coef=0.0)
    ends = [info for info in step_all(envs, 2 * K) if "intrinsic" in info]
    assert len(ends) == 2
    for info in ends:
        combined, extrinsic = info["intrinsic"]["advantages"], info["pome"]["advantages"]
        assert combined.dtype == extrinsic.dtype == np.float32
        assert np.array_equal(combined, extrinsic)
        assert np.any(info["intrinsic"]["intrinsic_advantages"] != 0)
    weighted = rnd(pome(toy()), extrinsic_key="pome", ext_coef=2.0, int_coef=0.5)
    info = step_all(weighted, K)[-1]
    expected = (2.0 * torch.from_numpy(info["pome"]["advantages"])
                + 0.5 * torch.from_numpy(info["intrinsic"]["intrinsic_advantages"]))
    assert np.array_equal(info["intrinsic"]["advantages"], expected.numpy())
    below = pome(rnd(toy(), extrinsic_key="pome"))
    with pytest.raises(RuntimeError, match="stack RNDVectorWrapper above"):
        step_all(below, K)


def stats_of(envs: Any) -> dict[str, Any]:
    """Every running statistic and the trainer's state, as plain values."""
    out = {"returns": envs.returns_filter.returns, "rms": envs.returns_rms.state_dict(),
           "optimizer": envs.trainer.optimizer.state_dict(),
           "generator": envs.trainer.generator.get_state(),
           "networks": envs.networks.state_dict()}
    if hasattr(envs, "obs_rms"):
        out["obs_rms"] = envs.obs_rms.state_dict()
    return copy.deepcopy(out)


def assert_same(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), path
    else:
        assert a == b, path


@pytest.mark.parametrize("make", [rnd, icm], ids=["rnd", "icm"])
def test_a_restored_wrapper_continues_exactly(make: Callable[..., Any]):
    straight = make(toy())
    straight.reset(seed=0)
    for t in range(2 * K):
        straight.step(actions(t, 2))
    saved = copy.deepcopy(straight.state_dict())
    saved_stats = stats_of(straight)
    rest = [straight.step(actions(t, 2))[4] for t in range(2 * K, 3 * K)]

    restored = make(toy(), seed=7, ext_coef=0.5)
    restored.reset(seed=0)
    for t in range(2 * K):         # the same env steps, other networks and statistics
        restored.step(actions(t, 2))
    restored.returns_filter.returns += 1.0
    restored.returns_rms.update(torch.tensor([5.0, 9.0]))
    if hasattr(restored, "obs_rms"):
        restored.obs_rms.update(torch.tensor([[5.0, 9.0]]))
    restored.load_state_dict(saved)
    assert_same(stats_of(restored), saved_stats)
    assert restored.ext_coef == 2.0
    again = [restored.step(actions(t, 2))[4] for t in range(2 * K, 3 * K)]
    assert_infos_equal(again[-1]["intrinsic"], rest[-1]["intrinsic"], skip=TIMING)
    assert_same(stats_of(restored), stats_of(straight))


def test_provided_intrinsic_values_replace_the_pass_over_the_observations():
    evaluated = rnd(toy())
    provided = rnd(toy(), int_value_fn=lambda obs: int_value_fn(obs))
    results = []
    for envs, give in ((evaluated, False), (provided, True)):
        obs, _ = envs.reset(seed=0)
        for t in range(K):
            if give:
                envs.provide_intrinsic_values(int_value_fn(torch.from_numpy(obs)))
            obs, *_, info = envs.step(actions(t, 2))
        results.append(info["intrinsic"])
    assert_infos_equal(results[0], results[1], skip=TIMING)
    with pytest.raises(ValueError, match="expected 2 values"):
        provided.provide_intrinsic_values(np.zeros(3))


def test_bad_arguments_are_refused_with_their_own_errors():
    for name in ("int_coef", "ext_coef"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
            rnd(toy(), **{name: -1.0})
    envs = rnd(toy())
    with pytest.raises(ValueError, match="int_coef"):
        envs.int_coef = -0.5
    frames = ToyVectorEnv(gym.spaces.Box(0, 255, (84, 84, 3), np.uint8), gym.spaces.Discrete(2),
                          start=lambda i, e: np.zeros((84, 84, 3), np.uint8),
                          dynamics=lambda i, s, a: (s, 0.0), schedules=[()])
    with pytest.raises(UnsupportedObservationSpace, match="84, 84"):
        rnd(frames)
    with pytest.raises(UnsupportedObservationSpace):
        icm(frames)
    indices = ToyVectorEnv(gym.spaces.Discrete(5), gym.spaces.Discrete(2),
                           start=lambda i, e: 0, dynamics=lambda i, s, a: (s, 0.0),
                           schedules=[()])
    with pytest.raises(UnsupportedObservationSpace, match="Discrete"):
        rnd(indices)
    with pytest.raises(ValueError, match="Discrete action"):
        icm(ToyVectorEnv.affine_box("same_step_object", alternating(LENGTHS)))
    with pytest.raises(ValueError, match="pass an int_value_fn"):
        rnd(toy(), int_value_fn=None, extrinsic_key="pome")
    with pytest.raises(ValueError, match="obs_rms has shape"):
        rnd(toy(), obs_rms=RunningMeanStd((3,)))
    with pytest.raises(ValueError, match="update_proportion"):
        rnd(toy(), update_proportion=0.0)
    with pytest.raises(ValueError, match="DISABLED"):
        rnd(_disabled())
    with pytest.raises(ValueError, match="already used"):
        step_all(rnd(rnd(toy())), K)
    with pytest.raises(RuntimeError, match="reset"):
        rnd(toy()).step(actions(0, 2))
    with pytest.raises(ValueError, match="SAME_STEP"):
        rnd(toy("next_step")).continue_from(np.zeros((2, 2), np.float32))
    assert isinstance(rnd(toy()).returns_filter, DiscountedReturnFilter)


def _disabled() -> ToyVectorEnv:
    env = toy()
    env.metadata = {"autoreset_mode": AutoresetMode.DISABLED}
    return env
