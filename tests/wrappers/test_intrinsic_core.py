"""The rollout-level functions of the reward-level bonuses: :func:`compute_rnd` and
:func:`compute_icm` against references assembled by hand on a tiny rollout (the networks
called directly, the per-env discounted sum and its spread in float64 NumPy, the non-episodic
GAE as a loop), and RND's random-agent observation statistics."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tests.toy_envs import ToyVectorEnv, alternating
from wrappers import Rollout
from wrappers.intrinsic import (
    DiscountedReturnFilter,
    ICMNetworks,
    RNDNetworks,
    RunningMeanStd,
    bonus_batch,
    compute_icm,
    compute_rnd,
    merge_observations,
    random_agent_obs_stats,
)
from wrappers.intrinsic.random_agent import random_actions

SPACE = gym.spaces.Box(-50.0, 50.0, (2,), np.float32)
ACTIONS = gym.spaces.Discrete(3)
K, N = 4, 2
INT_GAMMA, LAMBDA = 0.9, 0.8
PRIOR_COUNT = 1e-4  # RunningMeanStd's initial count (mean 0, variance 1)


def int_value_fn(obs: torch.Tensor) -> torch.Tensor:
    return 0.5 * obs[:, 0] - 0.25 * obs[:, 1] + 0.1


def tiny_rollout() -> Rollout:
    """4 steps of 2 envs: env 0's episode terminates at step 1, env 1's step 2 is no
    transition (a NEXT_STEP reset) and its step 0 is a forced step; one observation lies far
    out, so that RND's input clip binds."""
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(K, N, 2, generator=gen)
    next_obs = torch.randn(K, N, 2, generator=gen)
    next_obs[3, 0] = torch.tensor([40.0, -30.0])
    terminated = torch.zeros(K, N, dtype=torch.bool)
    terminated[1, 0] = True
    valid = torch.ones(K, N, dtype=torch.bool)
    valid[2, 1] = False
    forced = torch.zeros(K, N, dtype=torch.bool)
    forced[0, 1] = True
    return Rollout(
        obs=obs, actions=torch.randint(0, 3, (K, N), generator=gen),
        rewards=torch.randn(K, N, generator=gen), next_obs=next_obs, terminated=terminated,
        truncated=torch.zeros(K, N, dtype=torch.bool), valid=valid,
        values=torch.zeros(K, N), forced=forced)


def hand_normalised(raw: np.ndarray, valid: np.ndarray, gamma: float) -> tuple[np.ndarray, float,
                                                                                 np.ndarray]:
    """The bonus over the running std of its per-env discounted sum, from fresh statistics:
    ``(r^int, Var[G] after the merge, each env's last G)``."""
    g = np.zeros(raw.shape[1])
    samples = []
    for t in range(raw.shape[0]):
        g = np.where(valid[t], gamma * g + raw[t], g)
        samples.extend(g[valid[t]])
    s = np.array(samples)
    count, total = len(s), PRIOR_COUNT + len(s)
    delta = s.mean() - 0.0
    m2 = 1.0 * PRIOR_COUNT + s.var() * count + delta**2 * PRIOR_COUNT * count / total
    var = m2 / total
    return raw / np.sqrt(var), var, g


def hand_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
             valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``δ^int`` (no terminal mask) and its GAE through episode ends, passing over invalid steps."""
    delta = np.where(valid, rewards + INT_GAMMA * next_values - values, 0.0)
    adv = np.zeros_like(delta)
    carry = np.zeros(delta.shape[1])
    for t in reversed(range(delta.shape[0])):
        step = delta[t] + INT_GAMMA * LAMBDA * carry
        adv[t] = np.where(valid[t], step, 0.0)
        carry = np.where(valid[t], step, carry)
    return delta, adv


def fresh_stats() -> tuple[DiscountedReturnFilter, RunningMeanStd]:
    return DiscountedReturnFilter(INT_GAMMA, N), RunningMeanStd()


def check_against_hand(result, rollout: Rollout, raw_by_hand: torch.Tensor,
                       returns_filter: DiscountedReturnFilter,
                       returns_rms: RunningMeanStd) -> None:
    decisions = (rollout.valid & ~rollout.forced).numpy()
    raw = np.where(decisions, raw_by_hand.numpy(), 0.0)
    assert result.raw_bonus.dtype == torch.float32
    np.testing.assert_allclose(result.raw_bonus.numpy(), raw, rtol=1e-6)
    assert (result.raw_bonus.numpy()[~decisions] == 0).all()
    expected, var, last_g = hand_normalised(raw.astype(np.float64), decisions, INT_GAMMA)
    np.testing.assert_allclose(result.intrinsic_rewards.numpy(), expected, rtol=1e-5)
    assert returns_rms.var.item() == pytest.approx(var, rel=1e-6)
    assert result.return_std == pytest.approx(np.sqrt(var), rel=1e-6)
    np.testing.assert_allclose(returns_filter.returns.numpy(), last_g, rtol=1e-6)
    assert result.intrinsic_reward_mean == pytest.approx(expected[decisions].mean(), rel=1e-5)
    assert result.raw_bonus_mean == pytest.approx(raw[decisions].mean(), rel=1e-5)

    flat = rollout.obs.reshape(-1, 2)
    values = int_value_fn(flat).reshape(K, N).numpy().astype(np.float64)
    next_values = int_value_fn(rollout.next_obs.reshape(-1, 2)).reshape(K, N).numpy()
    delta, adv = hand_gae(result.intrinsic_rewards.numpy().astype(np.float64), values,
                          next_values.astype(np.float64), decisions)
    np.testing.assert_allclose(result.intrinsic_td_errors.numpy(), delta, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.intrinsic_advantages.numpy(), adv, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result.intrinsic_returns.numpy(),
                               np.where(decisions, adv + values, 0.0), rtol=1e-5, atol=1e-6)
    assert result.valid.tolist() == decisions.tolist()


def test_compute_rnd_against_the_networks_and_statistics_by_hand():
    rollout = tiny_rollout()
    networks = RNDNetworks(SPACE, torch.Generator().manual_seed(0), feature_dim=8)
    obs_rms = RunningMeanStd((2,))
    obs_rms.mean = torch.tensor([0.5, -0.2], dtype=torch.float64)
    obs_rms.var = torch.tensor([4.0, 0.25], dtype=torch.float64)
    weights = copy.deepcopy(networks.state_dict())
    returns_filter, returns_rms = fresh_stats()

    result = compute_rnd(rollout, networks, obs_rms, returns_filter, returns_rms,
                         int_value_fn=int_value_fn, int_gamma=INT_GAMMA, gae_lambda=LAMBDA)

    x = ((rollout.next_obs - torch.tensor([0.5, -0.2])) / torch.tensor([2.0, 0.5])).clamp(-5, 5)
    assert x.abs().max() == 5.0                      # the clip binds on one input
    with torch.no_grad():
        predicted, target = networks.predictor(x), networks.target(x)
    by_hand = 0.5 * ((predicted - target) ** 2).sum(-1)
    check_against_hand(result, rollout, by_hand, returns_filter, returns_rms)
    # the networks and the observation statistics are only read
    assert all(torch.equal(a, weights[k]) for k, a in networks.state_dict().items())
    assert obs_rms.mean.tolist() == [0.5, -0.2] and obs_rms.var.tolist() == [4.0, 0.25]


def test_compute_icm_against_the_networks_and_statistics_by_hand():
    rollout = tiny_rollout()
    networks = ICMNetworks(SPACE, ACTIONS, torch.Generator().manual_seed(0), feature_dim=4,
                           hidden=8)
    returns_filter, returns_rms = fresh_stats()
    result = compute_icm(rollout, networks, returns_filter, returns_rms, eta=0.5,
                         int_value_fn=int_value_fn, int_gamma=INT_GAMMA, gae_lambda=LAMBDA)
    with torch.no_grad():
        features = networks.encoder(rollout.obs.reshape(-1, 2))
        next_features = networks.encoder(rollout.next_obs.reshape(-1, 2))
        one_hot = F.one_hot(rollout.actions.reshape(-1), 3).float()
        predicted = networks.forward_model(torch.cat([features, one_hot], -1))
    by_hand = (0.5 * 0.5 * ((predicted - next_features) ** 2).sum(-1)).reshape(K, N)
    check_against_hand(result, rollout, by_hand, returns_filter, returns_rms)


def test_without_a_critic_only_the_rewards_and_given_values_equal_the_computed_ones():
    rollout = tiny_rollout()
    networks = RNDNetworks(SPACE, torch.Generator().manual_seed(0), feature_dim=8)
    bare = compute_rnd(rollout, networks, RunningMeanStd((2,)), *fresh_stats())
    assert bare.intrinsic_advantages is None and bare.intrinsic_values is None
    assert set(bare.as_info()) == {"raw_bonus", "intrinsic_rewards", "valid",
                                   "intrinsic_reward_mean", "raw_bonus_mean", "return_std",
                                   "bonus_train_loss", "bonus_time_s"}
    computed = compute_rnd(rollout, networks, RunningMeanStd((2,)), *fresh_stats(),
                           int_value_fn=int_value_fn)
    given = compute_rnd(
        rollout, networks, RunningMeanStd((2,)), *fresh_stats(),
        int_values=int_value_fn(rollout.obs.reshape(-1, 2)).reshape(K, N),
        int_next_values=int_value_fn(rollout.next_obs.reshape(-1, 2)).reshape(K, N))
    for name in ("intrinsic_values", "intrinsic_advantages", "intrinsic_returns"):
        assert torch.equal(getattr(computed, name), getattr(given, name)), name
    assert list(computed.diagnostics()) == ["intrinsic_reward_mean", "raw_bonus_mean",
                                            "return_std", "bonus_train_loss"]


def test_the_core_refuses_statistics_that_do_not_fit_the_rollout():
    rollout = tiny_rollout()
    networks = RNDNetworks(SPACE, torch.Generator().manual_seed(0), feature_dim=8)
    with pytest.raises(ValueError, match="3 envs"):
        compute_rnd(rollout, networks, RunningMeanStd((2,)), DiscountedReturnFilter(0.9, 3),
                    RunningMeanStd())
    with pytest.raises(ValueError, match="obs_rms has shape"):
        compute_rnd(rollout, networks, RunningMeanStd((3,)), *fresh_stats())
    with pytest.raises(ValueError, match="int_next_values is missing"):
        compute_rnd(rollout, networks, RunningMeanStd((2,)), *fresh_stats(),
                    int_values=torch.zeros(K, N))
    with pytest.raises(ValueError, match=r"int_next_values must have shape \(4, 2\)"):
        compute_rnd(rollout, networks, RunningMeanStd((2,)), *fresh_stats(),
                    int_values=torch.zeros(K, N), int_next_values=torch.zeros(K, N + 1))
    icm = ICMNetworks(SPACE, ACTIONS, torch.Generator().manual_seed(0), feature_dim=4)
    with pytest.raises(ValueError, match="eta"):
        compute_icm(rollout, icm, *fresh_stats(), eta=-1.0)


def test_the_fit_batch_and_the_observation_merge_take_the_decisions_only():
    rollout = tiny_rollout()
    decisions = rollout.valid & ~rollout.forced
    batch = bonus_batch(rollout)
    assert torch.equal(batch.next_obs, rollout.next_obs[decisions])
    assert torch.equal(batch.actions, rollout.actions[decisions])
    assert torch.equal(batch.obs, rollout.obs[decisions])
    merged, direct = RunningMeanStd((2,)), RunningMeanStd((2,))
    merge_observations(merged, rollout)
    direct.update(rollout.next_obs[decisions])
    assert torch.equal(merged.mean, direct.mean) and torch.equal(merged.var, direct.var)


def test_random_agent_statistics_merge_each_batch_of_observations_in_turn():
    envs = ToyVectorEnv.affine("same_step_object", alternating([3, 5]))
    stats = random_agent_obs_stats(envs, 7, np.random.default_rng(4), merge_every=3)
    # the same steps by hand: the reset's seed, then each step's actions, from the same rng
    rng = np.random.default_rng(4)
    rng.integers(2**31 - 1)
    twin = ToyVectorEnv.affine("same_step_object", alternating([3, 5]))
    twin.reset()
    seen = [twin.step(rng.integers(0, 3, size=2))[0] for _ in range(7)]
    by_hand = RunningMeanStd((2,))
    for start in (0, 3, 6):
        by_hand.update(torch.from_numpy(np.concatenate(seen[start:start + 3])))
    assert torch.equal(stats.mean, by_hand.mean) and torch.equal(stats.var, by_hand.var)
    assert stats.count == by_hand.count == pytest.approx(14 + PRIOR_COUNT)
    assert envs.steps == 7
    with pytest.raises(ValueError, match="obs_rms has shape"):
        random_agent_obs_stats(envs, 1, rng, obs_rms=RunningMeanStd((3,)))


def test_random_actions_cover_the_space_from_the_generator():
    rng = np.random.default_rng(0)
    discrete = random_actions(gym.spaces.Discrete(3, start=1), 1000, rng)
    assert set(discrete.tolist()) == {1, 2, 3}
    box = random_actions(gym.spaces.Box(-1.0, 2.0, (2,)), 500, rng)
    assert box.shape == (500, 2) and box.min() >= -1.0 and box.max() <= 2.0
    multi = random_actions(gym.spaces.MultiDiscrete([2, 4]), 500, rng)
    assert multi.shape == (500, 2) and multi[:, 1].max() == 3
    with pytest.raises(TypeError, match="no uniformly random action"):
        random_actions(gym.spaces.Box(-np.inf, np.inf, (2,)), 1, rng)


def test_the_return_filter_passes_over_invalid_steps():
    f = DiscountedReturnFilter(gamma=0.5, num_envs=2)
    valid = torch.tensor([[True, True], [False, True], [True, True]])
    g = f.update(torch.tensor([[1.0, 1.0], [100.0, 2.0], [3.0, 3.0]]), valid)
    # env 0 keeps G = 1 through its invalid step: 0.5·1 + 3 = 3.5
    assert g.tolist() == [[1.0, 1.0], [1.0, 2.5], [3.5, 4.25]]
