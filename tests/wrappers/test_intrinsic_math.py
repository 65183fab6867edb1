"""The intrinsic critic's equations, the running statistics, and RND's and ICM's losses and
bonuses, each on a hand-computed case."""

from __future__ import annotations

import math

import pytest
import torch

from wrappers.intrinsic.icm import forward_loss, icm_bonus, icm_loss, inverse_loss
from wrappers.intrinsic.returns import (
    combined_advantages,
    intrinsic_advantages,
    intrinsic_returns,
    intrinsic_td_error,
    intrinsic_value_loss,
)
from wrappers.intrinsic.rnd import rnd_bonus, rnd_predictor_loss, update_mask
from wrappers.intrinsic.running_stats import (
    DiscountedReturnFilter,
    RunningMeanStd,
    normalize_intrinsic_rewards,
)

D = torch.float64


def col(*values: float) -> torch.Tensor:
    """A ``(num_steps, 1)`` rollout column."""
    return torch.tensor(values, dtype=D).reshape(-1, 1)


def test_intrinsic_gae_runs_through_an_episode_end():
    # 3 steps of one env; an episode ends at step 1 (terminated), which the intrinsic return
    # does not see. γ = 0.5, λ = 0.5.
    r = col(1.0, 2.0, 4.0)
    v = col(0.5, 1.0, 2.0)          # V_int(s_t)
    v_next = col(1.0, 3.0, 1.0)     # V_int(s'_t): at t = 1 the final observation's value
    delta = intrinsic_td_error(r, v, v_next, gamma=0.5)
    # δ_0 = 1 + 0.5·1 − 0.5 = 1; δ_1 = 2 + 0.5·3 − 1 = 2.5; δ_2 = 4 + 0.5·1 − 2 = 2.5
    assert delta.flatten().tolist() == [1.0, 2.5, 2.5]
    adv = intrinsic_advantages(delta, gamma=0.5, gae_lambda=0.5)
    # Â_2 = 2.5; Â_1 = 2.5 + 0.25·2.5 = 3.125; Â_0 = 1 + 0.25·3.125 = 1.78125
    assert adv.flatten().tolist() == [1.78125, 3.125, 2.5]
    assert intrinsic_returns(adv, v).flatten().tolist() == [2.28125, 4.125, 4.5]


def test_intrinsic_gae_passes_over_invalid_steps():
    delta = col(1.0, 100.0, 2.0)
    valid = torch.tensor([[True], [False], [True]])
    adv = intrinsic_advantages(delta, gamma=0.5, gae_lambda=0.5, valid=valid)
    # Â_2 = 2; Â_1 = 0 (no transition); Â_0 = 1 + 0.25·Â_2 = 1.5
    assert adv.flatten().tolist() == [1.5, 0.0, 2.0]


def test_intrinsic_value_loss_is_half_the_mean_squared_error_unclipped():
    new = torch.tensor([1.0, 2.0, 5.0], dtype=D)
    ret = torch.tensor([0.0, 2.0, 1.0], dtype=D)
    assert intrinsic_value_loss(new, ret).item() == pytest.approx(0.5 * (1 + 0 + 16) / 3)
    mask = torch.tensor([True, True, False])
    assert intrinsic_value_loss(new, ret, mask).item() == pytest.approx(0.5 * 1 / 2)


def test_combined_advantage_weights_and_the_zero_coefficient_is_the_extrinsic_one():
    ext = torch.tensor([0.1, -0.3], dtype=torch.float32)
    intr = torch.tensor([2.0, 4.0], dtype=torch.float32)
    assert combined_advantages(ext, intr, 2.0, 1.0).tolist() == pytest.approx([2.2, 3.4])
    same = combined_advantages(ext, intr, 1.0, 0.0)
    assert torch.equal(same, ext)


def test_discounted_return_filter_runs_per_env_over_time_across_rollouts():
    f = DiscountedReturnFilter(gamma=0.5, num_envs=2)
    g = f.update(torch.tensor([[1.0, 10.0], [2.0, 20.0]]))
    assert g.tolist() == [[1.0, 10.0], [2.5, 25.0]]
    # the next rollout continues each env's sum: 0.5·2.5 + 3, 0.5·25 + 30
    assert f.update(torch.tensor([[3.0, 30.0]])).tolist() == [[4.25, 42.5]]


def test_running_mean_std_merges_batches_with_its_initial_count():
    rms = RunningMeanStd(epsilon=1e-4)
    rms.update(torch.tensor([1.0, 3.0]))
    # mean: 0 + (2 − 0)·2/2.0001; M2 = 1·1e-4 + 1·2 + 2²·(1e-4·2/2.0001)
    total = 2.0001
    assert rms.mean.item() == pytest.approx(4 / total, rel=1e-12)
    assert rms.var.item() == pytest.approx((1e-4 + 2 + 4 * 2e-4 / total) / total, rel=1e-12)
    assert rms.count == pytest.approx(total)
    # with a negligible initial count, two batches give the pooled mean and variance
    rms = RunningMeanStd(shape=(2,), epsilon=1e-12)
    a = torch.tensor([[1.0, 2.0], [3.0, 6.0], [5.0, 1.0]], dtype=D)
    b = torch.tensor([[0.0, 4.0], [8.0, 0.0]], dtype=D)
    rms.update(a)
    rms.update(b)
    both = torch.cat([a, b])
    assert torch.allclose(rms.mean, both.mean(0), rtol=1e-9)
    assert torch.allclose(rms.var, both.var(0, unbiased=False), rtol=1e-9)


def test_running_mean_std_normalizes_and_clips():
    rms = RunningMeanStd(shape=(2,))
    rms.mean = torch.tensor([1.0, 0.0], dtype=D)
    rms.var = torch.tensor([4.0, 0.01], dtype=D)
    out = rms.normalize(torch.tensor([[5.0, 1.0]]), clip=5.0)
    assert out.flatten().tolist() == pytest.approx([2.0, 5.0])   # (5−1)/2; 1/0.1 = 10, clipped
    assert out.dtype == torch.float32


def test_the_bonus_is_divided_by_the_spread_of_its_discounted_sum():
    f = DiscountedReturnFilter(gamma=0.5, num_envs=1)
    rms = RunningMeanStd(epsilon=1e-12)
    r = torch.tensor([[2.0], [4.0]])
    out = normalize_intrinsic_rewards(r, f, rms)
    # G = 2, 5: mean 3.5, variance 2.25, std 1.5
    assert rms.var.item() == pytest.approx(2.25)
    assert out.flatten().tolist() == pytest.approx([2 / 1.5, 4 / 1.5])


def test_running_statistics_round_trip_through_state_dicts():
    rms = RunningMeanStd(shape=(3,))
    rms.update(torch.randn(10, 3, generator=torch.Generator().manual_seed(0)))
    other = RunningMeanStd(shape=(3,))
    other.load_state_dict(rms.state_dict())
    assert torch.equal(other.mean, rms.mean) and torch.equal(other.var, rms.var)
    assert other.count == rms.count
    with pytest.raises(ValueError, match="shape"):
        RunningMeanStd(shape=(2,)).load_state_dict(rms.state_dict())
    f = DiscountedReturnFilter(0.9, 2)
    f.update(torch.ones(3, 2))
    g = DiscountedReturnFilter(0.9, 2)
    g.load_state_dict(f.state_dict())
    assert torch.equal(g.returns, f.returns)


def test_rnd_bonus_and_predictor_loss_on_a_hand_case():
    predicted = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    target = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    assert rnd_bonus(predicted, target).tolist() == [2.5, 12.5]      # ½(1 + 4), ½(9 + 16)
    # mean over features per sample: 2.5, 12.5; the mask keeps the second only
    loss = rnd_predictor_loss(predicted, target, torch.tensor([0.0, 1.0]))
    assert loss.item() == pytest.approx(12.5)
    assert rnd_predictor_loss(predicted, target, torch.zeros(2)).item() == 0.0


def test_update_mask_keeps_about_the_proportion_from_its_generator():
    mask = update_mask(10_000, 0.25, torch.Generator().manual_seed(1))
    assert set(mask.unique().tolist()) <= {0.0, 1.0}
    assert 0.23 < mask.mean().item() < 0.27
    again = update_mask(10_000, 0.25, torch.Generator().manual_seed(1))
    assert torch.equal(mask, again)


def test_icm_losses_and_bonus_on_a_hand_case():
    predicted = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    next_features = torch.tensor([[0.0, 1.0], [0.0, 0.0]])
    assert icm_bonus(predicted, next_features, eta=0.5).tolist() == [0.25, 1.0]
    assert forward_loss(predicted, next_features).item() == pytest.approx(0.5 * (1 + 4) / 2)
    logits = torch.tensor([[0.0, 0.0], [math.log(3.0), 0.0]])
    actions = torch.tensor([1, 0])
    # −log ½ and −log ¾
    expected = (math.log(2.0) + math.log(4 / 3)) / 2
    assert inverse_loss(logits, actions).item() == pytest.approx(expected)
    assert icm_loss(torch.tensor(1.0), torch.tensor(2.0)).item() == pytest.approx(0.8 + 0.4)
