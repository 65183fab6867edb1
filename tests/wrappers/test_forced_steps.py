"""Steps the env forced (``info["forced_action"]``): semi-MDP steps of the decision before them.

A forced step is no decision of the agent, but its reward and discount belong to the last
decision before it in the same episode, and the advantage recursion passes through it. The
numbers below are computed by hand from the equations in :mod:`wrappers.pome_math`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from pome_cli.envs.env_wrappers import AtariLearningSignals
from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.run_logger import RunLogger
from tests.envs.test_fire_after_life_loss import ACTION_SET, _FakeAtari
from wrappers import PomeVectorWrapper, Rollout, compute_pome
from wrappers.pome_wrapper import FORCED_ACTION_KEY

G = 0.9
TOL = {"rtol": 1e-5, "atol": 1e-6}
"""float32 sums of numbers up to ~13."""


class StandStill(torch.nn.Module):
    """``T̂(s, a) = s``, ``r̂ = 0``."""

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return obs, torch.zeros(len(obs))


def value(obs: torch.Tensor) -> torch.Tensor:
    """``V(s) = 0.1 s + 0.1`` of the one-number state ``s = t``."""
    return 0.1 * obs[:, 0] + 0.1


def life_loss_rollout(life_loss_terminal: bool) -> Rollout:
    """One env, six steps, ``s_t = t``: a life is lost at step 0, steps 1–3 are forced (reward
    5 each: the relaunch), steps 4 and 5 are decisions (rewards 1 and 0)."""

    def column(*xs: Any, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.tensor(xs, dtype=dtype).reshape(6, 1)

    states = torch.arange(7, dtype=torch.float32).reshape(7, 1, 1)
    terminated = column(life_loss_terminal, False, False, False, False, False, dtype=torch.bool)
    return Rollout(
        obs=states[:6],
        actions=torch.zeros(6, 1, dtype=torch.long),
        rewards=column(0.0, 5.0, 5.0, 5.0, 1.0, 0.0),
        next_obs=states[1:],
        terminated=terminated,
        truncated=torch.zeros(6, 1, dtype=torch.bool),
        valid=torch.ones(6, 1, dtype=torch.bool),
        values=value(states[:6].reshape(6, 1)).reshape(6, 1),
        forced=column(False, True, True, True, False, False, dtype=torch.bool),
    )


def run(rollout: Rollout, target: str, gae_lambda: float = 1.0, alpha: float = 0.1) -> Any:
    return compute_pome(rollout, value_fn=value, dynamics_model=StandStill(), gamma=G,
                        gae_lambda=gae_lambda, alpha=alpha, target=target)


# V(s_t) = 0.1 t + 0.1: V(s_0..s_6) = 0.1, 0.2, …, 0.7.
def test_a_life_loss_that_is_not_terminal_carries_the_forced_rewards() -> None:
    result = run(life_loss_rollout(life_loss_terminal=False), "model_free")
    # Q_f,0 = r_0 + γ r_1 + γ² r_2 + γ³ r_3 + γ⁴ V(s_4): the relaunch is part of step 0.
    q_f0 = 0 + G * 5 + G**2 * 5 + G**3 * 5 + G**4 * 0.5
    q_f4, q_f5 = 1 + G * 0.6, 0 + G * 0.7
    expected_q = [q_f0, 0, 0, 0, q_f4, q_f5]
    np.testing.assert_allclose(result.model_free_targets.flatten(), expected_q, **TOL)
    d0, d4, d5 = q_f0 - 0.1, q_f4 - 0.5, q_f5 - 0.6
    np.testing.assert_allclose(result.td_errors.flatten(), [d0, 0, 0, 0, d4, d5], **TOL)
    # λ = 1: Â_5 = δ_5, Â_4 = δ_4 + γ Â_5, Â_0 = δ_0 + γ⁴ Â_4 (four env steps, one decision).
    a5 = d5
    a4 = d4 + G * a5
    a0 = d0 + G**4 * a4
    np.testing.assert_allclose(result.advantages.flatten(), [a0, 0, 0, 0, a4, a5], **TOL)
    # The same as counting every step with λ = 1 (telescoping): the discounted rewards to the
    # rollout's end plus γ⁶ V(s_6), minus V(s_0).
    rewards = [0, 5, 5, 5, 1, 0]
    discounted = sum(G**j * r for j, r in enumerate(rewards))
    assert a0 == pytest.approx(discounted + G**6 * 0.7 - 0.1, rel=1e-5)
    assert result.valid.flatten().tolist() == [True, False, False, False, True, True]
    assert result.forced.flatten().tolist() == [False, True, True, True, False, False]
    np.testing.assert_allclose(result.returns.flatten()[[0, 4, 5]], [a0 + 0.1, a4 + 0.5, a5 + 0.6],
                               **TOL)


def test_lambda_applies_once_per_decision() -> None:
    result = run(life_loss_rollout(life_loss_terminal=False), "model_free", gae_lambda=0.5)
    q_f0 = 0 + G * 5 + G**2 * 5 + G**3 * 5 + G**4 * 0.5
    d0, d4, d5 = q_f0 - 0.1, 1 + G * 0.6 - 0.5, G * 0.7 - 0.6
    a4 = d4 + G * 0.5 * d5
    a0 = d0 + 0.5 * G**4 * a4
    np.testing.assert_allclose(result.advantages.flatten(), [a0, 0, 0, 0, a4, d5], **TOL)


def test_a_terminal_life_loss_hides_the_relaunch_as_ppo2_does() -> None:
    result = run(life_loss_rollout(life_loss_terminal=True), "model_free")
    # Step 0 is terminal: Q_f,0 = r_0 = 0; the forced steps follow no decision of an episode.
    d4, d5 = 1 + G * 0.6 - 0.5, G * 0.7 - 0.6
    np.testing.assert_allclose(result.model_free_targets.flatten(), [0, 0, 0, 0, 1.54, 0.63],
                               **TOL)
    np.testing.assert_allclose(result.advantages.flatten(),
                               [0 - 0.1, 0, 0, 0, d4 + G * d5, d5], **TOL)


def test_pome_targets_over_a_semi_mdp_step() -> None:
    result = run(life_loss_rollout(life_loss_terminal=False), "pome", alpha=0.1)
    # One-step targets at step 0: q_f = r_0 + γ V(s_1) = 0.18, q_b = r̂ + γ V(T̂(s_0)) = 0.09;
    # the forced continuation c_0 = Q_f,0 − q_f is shared, so Q_b,0 = Q_f,0 − 0.09.
    q_f0 = 0 + G * 5 + G**2 * 5 + G**3 * 5 + G**4 * 0.5
    q_b = [q_f0 - 0.09, 0, 0, 0, 0 + G * 0.5, 0 + G * 0.6]
    np.testing.assert_allclose(result.model_based_targets.flatten(), q_b, **TOL)
    # ε = |Q_b − Q_f| = 0.09, |0.45 − 1.54| = 1.09, |0.54 − 0.63| = 0.09; ε̄ = 0.09 (decisions).
    np.testing.assert_allclose(result.discrepancies.flatten(), [0.09, 0, 0, 0, 1.09, 0.09],
                               **TOL)
    assert result.discrepancy_median == pytest.approx(0.09, rel=1e-5)
    # bonus_4 = α · clip(1.09 − 0.09, −|δ_4|, |δ_4|) = 0.1 · 1.0, δ_4 = 1.54 − 0.5 = 1.04.
    np.testing.assert_allclose(result.bonuses.flatten(), [0, 0, 0, 0, 0.1, 0], atol=1e-6)
    d0, d4, d5 = q_f0 - 0.1, 1.04 + 0.1, 0.03
    a4 = d4 + G * d5
    np.testing.assert_allclose(result.advantages.flatten(), [d0 + G**4 * a4, 0, 0, 0, a4, d5],
                               rtol=1e-5)


def test_model_based_target_sums_the_forced_rewards_too() -> None:
    result = run(life_loss_rollout(life_loss_terminal=False), "model_based")
    q_f0 = 0 + G * 5 + G**2 * 5 + G**3 * 5 + G**4 * 0.5
    d0, d4, d5 = q_f0 - 0.09 - 0.1, G * 0.5 - 0.5, G * 0.6 - 0.6
    a4 = d4 + G * d5
    np.testing.assert_allclose(result.advantages.flatten(), [d0 + G**4 * a4, 0, 0, 0, a4, d5],
                               **TOL)


def test_without_forced_steps_the_result_is_unchanged() -> None:
    rollout = life_loss_rollout(life_loss_terminal=False)
    plain = Rollout(**{**rollout.__dict__, "forced": None})
    none_forced = Rollout(**{**rollout.__dict__, "forced": torch.zeros(6, 1, dtype=torch.bool)})
    for target in ("pome", "model_free", "model_based"):
        a, b = run(plain, target), run(none_forced, target)
        torch.testing.assert_close(a.advantages, b.advantages)
        torch.testing.assert_close(a.returns, b.returns)


# ------------------------------------------------------------------- wrapper and learner
@pytest.mark.parametrize("life_loss_terminal", [False, True])
def test_the_wrapper_folds_forced_steps_into_the_life_loss_step(life_loss_terminal: bool) -> None:
    """The fake ALE env of tests.envs.test_fire_after_life_loss: reward 1 a step, a life lost
    at step 2 (index 1), then NOOP, FIRE, 2 forced (indices 2–4); a zero critic, γ 0.9, λ 1."""
    env = AtariLearningSignals(_FakeAtari(), fire_on_life_loss=True, action_set=ACTION_SET,
                               life_loss_terminal=life_loss_terminal)
    envs = PomeVectorWrapper(env, lambda o: torch.zeros(len(o)), num_steps=6, gamma=G,
                             gae_lambda=1.0, target="model_free")
    envs.reset()
    for _ in range(6):
        *_, info = envs.step(np.array([3, 3]))
    result = info["pome"]
    assert result["forced"][:, 0].tolist() == [False, False, True, True, True, False]
    assert result["valid"][:, 0].tolist() == [True, True, False, False, False, True]
    adv = result["advantages"][:, 0]
    if life_loss_terminal:
        # The life-loss step is terminal: its own reward only; the relaunch is hidden.
        assert adv[1] == pytest.approx(1.0)
    else:
        # Its reward, the three relaunch rewards and the next decision's: Σ_{j<5} γ^j.
        assert adv[1] == pytest.approx(sum(G**j for j in range(5)))
        assert adv[0] == pytest.approx(sum(G**j for j in range(6)))
    assert (adv[2:5] == 0).all()
    # Env 1 never loses a life: plain GAE.
    assert result["advantages"][0, 1] == pytest.approx(sum(G**j for j in range(6)))


class ForcedEvery4th(gym.Wrapper):
    """CartPole whose every 4th step reports ``forced_action`` (an action shield, say)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.count = 0

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        info = dict(info)
        info[FORCED_ACTION_KEY] = self.count % 4 == 0
        return obs, reward, terminated, truncated, info


@pytest.mark.usefixtures("sb3_logs_in_tmp_path")
def test_the_sb3_callback_reads_forced_steps_from_the_infos() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from wrappers.sb3 import PomeCallback

    env = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=ForcedEvery4th)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=1)
    pome = PomeCallback(alpha=0.1, seed=1, target="model_free")
    model.learn(32, callback=pome)
    rollout, result = pome.last_rollout, pome.last_result
    assert rollout.forced is not None
    assert rollout.forced[:, 0].tolist() == [(t + 1) % 4 == 0 for t in range(32)]
    assert (result.advantages[rollout.forced] == 0).all()
    again = compute_pome(rollout, value_fn=lambda o: model.policy.predict_values(o).reshape(-1),
                         dynamics_model=None, gamma=model.gamma, gae_lambda=model.gae_lambda,
                         alpha=0.0, target="model_free")
    torch.testing.assert_close(again.advantages, result.advantages)


def test_the_learner_logs_the_share_of_forced_slots(tmp_path: Path) -> None:
    """Breakout, a random-ish fresh policy, life losses not terminal: the relaunch steps are
    forced, and ``charts/forced_share`` is their share of the rollout's slots."""
    cfg = config_mod.resolve("atari-ppo", [
        "env.id=Breakout", "env.num_envs=1", "env.life_loss_terminal=false",
        "ppo.num_steps=256", "ppo.num_minibatches=1", "ppo.update_epochs=1",
        "ppo.total_timesteps=256", "pome.model_epochs=1",
    ])
    trainer = PPOTrainer(cfg)
    seen: list[tuple[float, float]] = []
    original = trainer.envs.pome_info

    def spy(last_info: dict[str, Any]) -> dict[str, Any]:
        pome_info = original(last_info)
        seen.append((float(pome_info["forced"].mean()), float(pome_info["valid"].mean())))
        return pome_info

    trainer.envs.pome_info = spy  # type: ignore[method-assign]
    logged: list[Any] = []
    logger = RunLogger(tmp_path, config=config_mod.to_dict(cfg), run_name="t", track=False)
    try:
        trainer.train(tmp_path, logger, on_iteration=logged.append)
    finally:
        logger.close()
        trainer.close()
    assert [m["charts/forced_share"] for m in logged] == [share for share, _ in seen]
    # A fresh policy loses lives in Breakout within 256 slots; the forced slots are no
    # decisions.
    assert sum(share for share, _ in seen) > 0
    assert all(share + valid == pytest.approx(1.0) for share, valid in seen)
