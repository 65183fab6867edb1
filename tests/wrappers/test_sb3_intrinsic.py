"""The SB3 callback for RND and ICM: ``IntrinsicBonusCallback`` on an unmodified PPO.

With ``int_coef = 0`` and ``ext_coef = 1`` the buffer is SB3's own, bit for bit; otherwise the
advantages are ``ext_coef · Â^ext + int_coef · Â^int`` with ``Â^int`` recomputed here by
``compute_rnd`` / ``compute_icm`` from copies of the callback's state taken just before its
rollout end, and the returns stay the extrinsic ones. After ``PomeCallback`` the extrinsic
advantages are POME's.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env

from wrappers.intrinsic import UnsupportedObservationSpace, compute_icm, compute_rnd
from wrappers.sb3 import IntrinsicBonusCallback, PomeCallback
from wrappers.sb3.intrinsic_critic import IntrinsicCritic

N_STEPS = 32


class Capture(BaseCallback):
    """Copies the buffer's advantages and returns at rollout end, and, given the bonus
    callback that follows, copies of its state (what its rollout end starts from)."""

    def __init__(self, bonus: IntrinsicBonusCallback | None = None) -> None:
        super().__init__()
        self.bonus = bonus
        self.advantages: list[np.ndarray] = []
        self.returns: list[np.ndarray] = []
        self.states: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.rollout_buffer
        self.advantages.append(buffer.advantages.copy())
        self.returns.append(buffer.returns.copy())
        if self.bonus is not None:
            b = self.bonus
            self.states.append(copy.deepcopy({
                "networks": b.networks, "obs_rms": b.obs_rms, "critic": b.critic,
                "returns_filter": b.returns_filter, "returns_rms": b.returns_rms}))


def small_ppo(seed: int = 1) -> PPO:
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0,
                       env_kwargs={"max_episode_steps": 20})
    return PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=64, n_epochs=1, seed=seed)


def recompute(bonus: IntrinsicBonusCallback, state: dict[str, Any]) -> torch.Tensor:
    """``Â^int`` of the bonus's latest rollout from the state copied before it."""
    rollout = bonus.last_rollout
    assert rollout is not None
    options = {"int_value_fn": state["critic"], "int_gamma": bonus.int_gamma,
               "gae_lambda": float(bonus.model.gae_lambda)}
    if bonus.bonus == "rnd":
        result = compute_rnd(rollout, state["networks"], state["obs_rms"],
                             state["returns_filter"], state["returns_rms"], **options)
    else:
        result = compute_icm(rollout, state["networks"], state["returns_filter"],
                             state["returns_rms"], eta=bonus.eta, **options)
    assert result.intrinsic_advantages is not None
    return result.intrinsic_advantages


def test_a_zero_intrinsic_coefficient_reproduces_sb3_exactly() -> None:
    plain = Capture()
    small_ppo().learn(3 * 2 * N_STEPS, callback=plain)
    bonus = IntrinsicBonusCallback("rnd", int_coef=0.0, ext_coef=1.0, feature_dim=16, seed=0)
    after = Capture()
    small_ppo().learn(3 * 2 * N_STEPS, callback=CallbackList([bonus, after]))
    assert bonus.rollouts == len(after.advantages) == len(plain.advantages) == 3
    for a, b in zip(plain.advantages + plain.returns, after.advantages + after.returns,
                    strict=True):
        np.testing.assert_array_equal(a, b)
    assert bonus.last_result is not None and bonus.last_result.raw_bonus_mean > 0


@pytest.mark.parametrize("name", ["rnd", "icm"])
def test_the_advantages_are_the_weighted_sum_with_the_recomputed_intrinsic_ones(
        name: str) -> None:
    bonus = IntrinsicBonusCallback(name, int_coef=0.5, ext_coef=2.0, feature_dim=16, seed=0)
    before, after = Capture(bonus), Capture()
    model = small_ppo()
    intrinsic: list[torch.Tensor] = []

    class Recompute(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            intrinsic.append(recompute(bonus, before.states[-1]))

    model.learn(2 * 2 * N_STEPS, callback=CallbackList([before, bonus, after, Recompute()]))
    assert len(intrinsic) == 2
    for ext, combined, ext_ret, ret, a_int in zip(
            before.advantages, after.advantages, before.returns, after.returns, intrinsic,
            strict=True):
        assert float(a_int.abs().max()) > 0
        np.testing.assert_allclose(combined, 2.0 * ext + 0.5 * a_int.numpy(),
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(ret, ext_ret)  # SB3's value head: the extrinsic return
    assert bonus.last_result is not None
    np.testing.assert_array_equal(bonus.last_result.intrinsic_advantages.numpy(),
                                  intrinsic[-1].numpy())
    logged = model.logger.name_to_value
    assert np.isfinite(logged["intrinsic/critic_loss"])


def test_the_intrinsic_critic_trains_on_a_fixed_rollout() -> None:
    space = spaces.Box(-5.0, 5.0, (4,))
    critic = IntrinsicCritic(space, torch.Generator().manual_seed(0),
                             torch.Generator().manual_seed(1), epochs=2)
    gen = torch.Generator().manual_seed(2)
    obs = torch.randn(64, 4, generator=gen)
    returns = obs[:, 0] * 2.0 + 1.0
    losses = [critic.loss(obs, returns)]
    for _ in range(5):
        critic.fit(obs, returns)
        losses.append(critic.loss(obs, returns))
    assert losses[-1] < 0.5 * losses[0], losses


def test_the_callback_trains_its_critic_and_networks() -> None:
    bonus = IntrinsicBonusCallback("rnd", feature_dim=16, seed=0)
    model = small_ppo()
    model.learn(2 * N_STEPS, callback=bonus)
    assert bonus.critic is not None and bonus.networks is not None
    critic0 = copy.deepcopy(bonus.critic.state_dict())
    predictor0 = copy.deepcopy(bonus.networks.state_dict())
    model.learn(2 * N_STEPS, callback=bonus, reset_num_timesteps=False)
    assert any(not torch.equal(p, critic0[k]) for k, p in bonus.critic.state_dict().items())
    changed = {k for k, p in bonus.networks.state_dict().items()
               if not torch.equal(p, predictor0[k])}
    assert changed and all(k.startswith("predictor.") for k in changed)


def test_after_pome_the_extrinsic_advantages_are_pomes() -> None:
    pome = PomeCallback(alpha=0.5, seed=0)
    bonus = IntrinsicBonusCallback("rnd", int_coef=1.0, ext_coef=2.0, feature_dim=16, seed=0)
    mid, after = Capture(bonus), Capture()
    pome_results: list[np.ndarray] = []
    int_advantages: list[np.ndarray] = []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            assert pome.last_result is not None and bonus.last_result is not None
            pome_results.append(pome.last_result.advantages.numpy().copy())
            int_advantages.append(bonus.last_result.intrinsic_advantages.numpy().copy())

    small_ppo().learn(2 * 2 * N_STEPS, callback=CallbackList([pome, mid, bonus, after, Record()]))
    assert len(pome_results) == 2
    for pome_adv, ext, combined, ext_ret, ret, a_int in zip(
            pome_results, mid.advantages, after.advantages, mid.returns, after.returns,
            int_advantages, strict=True):
        np.testing.assert_array_equal(ext, pome_adv)
        np.testing.assert_allclose(combined, 2.0 * pome_adv + a_int, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(ret, ext_ret)


def test_pome_after_the_bonus_is_refused() -> None:
    callbacks = CallbackList([IntrinsicBonusCallback("rnd", feature_dim=16, seed=0),
                              PomeCallback(alpha=0.1, seed=0)])
    with pytest.raises(ValueError, match="PomeCallback comes after IntrinsicBonusCallback"):
        small_ppo().learn(2 * N_STEPS, callback=callbacks)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"int_coef": -1.0}, "int_coef"),
    ({"ext_coef": -0.5}, "ext_coef"),
    ({"bonus": "curiosity"}, "unknown bonus 'curiosity'"),
])
def test_bad_arguments(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match) as excinfo:
        IntrinsicBonusCallback(**kwargs)
    assert "\n" not in str(excinfo.value)


def test_an_observation_space_without_an_encoder_is_refused_when_learn_starts() -> None:
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=64, n_epochs=1, seed=1)
    model.observation_space = spaces.Box(-1.0, 1.0, (2, 2))  # no encoder for a 2-d Box
    with pytest.raises(UnsupportedObservationSpace, match="1-d Box vectors"):
        model.learn(N_STEPS, callback=IntrinsicBonusCallback("rnd"))


def test_an_off_policy_algorithm_is_refused_in_the_callbacks_name() -> None:
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", "CartPole-v1", learning_starts=0, seed=0)
    with pytest.raises(TypeError, match="IntrinsicBonusCallback needs an on-policy algorithm"):
        model.learn(8, callback=IntrinsicBonusCallback("rnd"))
