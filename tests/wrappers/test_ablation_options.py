"""The ablation options of the studies, each off in every paper preset.

* ``clip_bonus=False``: the bonus is ``α · (ε_t − ε̄)``, without the clip to ``±|δ_t|``;
* ``model_objective="reward_driven"``: the reward-driven dynamics model, trained
  on ``c_T · (L_T/cells + L_r)`` with the reward head's gradient reaching the hidden layer;
* ``critic_target="model_free"``: ``L_v`` regresses the plain GAE plus ``V``
  (``model_free_returns``) while the policy's advantage keeps the bonus.

Checked by hand on the core's three-step example, against the float64 reference of the
paper's equations, by the gradients the reward loss sends, by the trainer's loss computed by
hand, and through the config into the learner's wrapper.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from pome_cli.learning import schedules
from pome_cli.learning.episodes import EpisodeStats
from pome_cli.learning.learner import PPOTrainer
from pome_cli.learning.timing import PhaseTimer
from pome_cli.runs import config as config_mod
from pome_cli.runs.errors import UserError
from tests.paper_reference import ARRAY_FIELDS, SCALAR_FIELDS, paper_quantities
from tests.toy_envs import MODES
from tests.wrappers.test_wrapper_reference import (
    ALPHA,
    GAE_LAMBDA,
    GAMMA,
    make_wrapper,
    model_np,
    run,
    value_np,
)
from wrappers import (
    DynamicsModelTrainer,
    FrameDynamicsModel,
    GridDynamicsModel,
    Rollout,
    VectorDynamicsModel,
    build_dynamics_model,
    compute_pome,
)
from wrappers.pome_math import exploration_bonus


class StandStill(torch.nn.Module):
    """Predicts "nothing moves, no reward"."""

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return obs, torch.zeros(len(obs))


def three_steps() -> Rollout:
    """The core's docstring example: one env, three steps, the episode terminates at the end."""
    column = lambda *xs: torch.tensor(xs).reshape(3, 1)  # noqa: E731
    return Rollout(
        obs=column(0.0, 1.0, 2.0)[..., None],
        actions=torch.zeros(3, 1, dtype=torch.long),
        rewards=column(1.0, 0.0, 1.0),
        next_obs=column(1.0, 2.0, 3.0)[..., None],
        terminated=column(False, False, True),
        truncated=torch.zeros(3, 1, dtype=torch.bool),
        valid=torch.ones(3, 1, dtype=torch.bool),
        values=torch.full((3, 1), 0.5),
    )


# ------------------------------------------------------------------------- the clip removed
def test_the_unclipped_bonus_by_hand() -> None:
    # ε = (1, 0, 1), ε̄ = 1, δ = (0.95, −0.05, 0.5), α = 0.5: the clip holds the middle bonus
    # at −α|δ| = −0.025; without it the bonus is α(ε − ε̄) = −0.5.
    eps, delta = torch.tensor([1.0, 0.0, 1.0]), torch.tensor([0.95, -0.05, 0.5])
    clipped = exploration_bonus(eps, 1.0, delta, 0.5)
    unclipped = exploration_bonus(eps, 1.0, delta, 0.5, clip=False)
    torch.testing.assert_close(clipped, torch.tensor([0.0, -0.025, 0.0]))
    torch.testing.assert_close(unclipped, torch.tensor([0.0, -0.5, 0.0]))

    result = compute_pome(
        three_steps(), value_fn=lambda s: torch.full((len(s),), 0.5),
        dynamics_model=StandStill(), gamma=0.9, gae_lambda=1.0, alpha=0.5, clip_bonus=False,
    )
    # δ^POME = (0.95, −0.55, 0.5); Â_3 = 0.5, Â_2 = −0.55 + 0.9·0.5 = −0.1,
    # Â_1 = 0.95 + 0.9·(−0.1) = 0.86.
    torch.testing.assert_close(result.bonuses.flatten(), torch.tensor([0.0, -0.5, 0.0]))
    torch.testing.assert_close(result.pome_td_errors.flatten(), torch.tensor([0.95, -0.55, 0.5]))
    torch.testing.assert_close(result.advantages.flatten(), torch.tensor([0.86, -0.1, 0.5]))
    # The clip would bind on the middle step: |ε − ε̄| = 1 > |δ| = 0.05.
    assert result.clip_share == pytest.approx(1 / 3)
    assert result.bonus_to_td_ratio == pytest.approx((0.5 / 3) / (1.5 / 3))


@pytest.mark.parametrize("mode", MODES)
def test_the_unclipped_wrapper_matches_the_reference(mode: str) -> None:
    wrapper = make_wrapper(mode, clip_bonus=False)
    records, results, _ = run(wrapper, 3)
    wrapper.close()
    unbounded = 0
    for rec, result in zip(records, results, strict=True):
        ref = paper_quantities(rec.arrays(), value_np, model_np, gamma=GAMMA,
                               gae_lambda=GAE_LAMBDA, alpha=ALPHA, clip=False)
        valid = ref["valid"]
        for name in ARRAY_FIELDS:
            np.testing.assert_allclose(result[name][valid], ref[name][valid], rtol=1e-5,
                                       atol=1e-5, err_msg=name)
        for name in SCALAR_FIELDS:
            np.testing.assert_allclose(result[name], ref[name], rtol=1e-5, atol=1e-5,
                                       err_msg=name)
        unbounded += int((np.abs(ref["bonuses"]) > ALPHA * np.abs(ref["td_errors"]) + 1e-9)
                         [valid].sum())
    assert unbounded > 0  # the scenario has bonuses the clip would have cut


def test_clip_bonus_is_checked() -> None:
    with pytest.raises(TypeError, match="clip_bonus must be a bool"):
        compute_pome(three_steps(), value_fn=lambda s: torch.zeros(len(s)),
                     dynamics_model=StandStill(), gamma=0.9, gae_lambda=1.0, alpha=0.5,
                     clip_bonus="no")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="clip_bonus must be a bool"):
        make_wrapper("next_step", clip_bonus=0)


# ---------------------------------------------------------------- the reward-driven model
def _reward_grad_on_hidden(model: torch.nn.Module, obs: torch.Tensor,
                           actions: torch.Tensor) -> float:
    """The norm of the gradient that ``L_r`` alone sends to the model's hidden layer."""
    _, reward = model(obs, actions)
    (reward - 1.0).pow(2).mean().backward()
    hidden = model.body[0] if isinstance(model, VectorDynamicsModel) else model.hidden
    return 0.0 if hidden.weight.grad is None else float(hidden.weight.grad.norm())


def _models(detach: bool) -> list[tuple[torch.nn.Module, torch.Tensor, torch.Tensor]]:
    torch.manual_seed(0)
    grid = GridDynamicsModel((10, 10, 4), 3, detach_reward=detach)
    frame = FrameDynamicsModel((4, 84, 84), 3, detach_reward=detach)
    vector = VectorDynamicsModel(5, 2, discrete_actions=False, detach_reward=detach)
    return [
        (grid, (torch.rand(6, 10, 10, 4) > 0.7).float(), torch.randint(0, 3, (6,))),
        (frame, torch.randint(0, 256, (2, 4, 84, 84)).float(), torch.randint(0, 3, (2,))),
        (vector, torch.randn(6, 5), torch.randn(6, 2)),
    ]


def test_the_reward_loss_reaches_the_hidden_layer_only_when_asked() -> None:
    for model, obs, actions in _models(detach=True):
        assert _reward_grad_on_hidden(model, obs, actions) == 0.0, type(model).__name__
    for model, obs, actions in _models(detach=False):
        assert _reward_grad_on_hidden(model, obs, actions) > 0.0, type(model).__name__


def test_the_default_models_follow_detach_reward() -> None:
    grid_space = spaces.Box(0, 1, (10, 10, 4), dtype=np.bool_)
    frames = spaces.Box(0, 255, (4, 84, 84), dtype=np.uint8)
    for space in (grid_space, frames):
        assert build_dynamics_model(space, spaces.Discrete(3)).detach_reward is True
        assert build_dynamics_model(space, spaces.Discrete(3),
                                    detach_reward=False).detach_reward is False
    with pytest.raises(TypeError, match="detach_reward must be a bool"):
        GridDynamicsModel((10, 10, 4), 3, detach_reward=1)  # type: ignore[arg-type]


@pytest.mark.parametrize("objective", ["paper", "reward_driven"])
def test_the_trainers_loss_by_hand(objective: str) -> None:
    """One epoch of one minibatch: ``fit`` returns the loss before its one step, which is
    the full rollout's loss of the initial model, computed here from its forward."""
    torch.manual_seed(1)
    k, n, shape = 4, 2, (10, 10, 4)
    obs = (torch.rand(k, n, *shape) > 0.7).float()
    next_obs = (torch.rand(k, n, *shape) > 0.7).float()
    rollout = Rollout(
        obs=obs, actions=torch.randint(0, 3, (k, n)), rewards=torch.randn(k, n),
        next_obs=next_obs, terminated=torch.zeros(k, n, dtype=torch.bool),
        truncated=torch.zeros(k, n, dtype=torch.bool), valid=torch.ones(k, n, dtype=torch.bool),
        values=torch.zeros(k, n),
    )
    model = GridDynamicsModel(shape, 3, detach_reward=objective == "paper")
    with torch.no_grad():
        pred_next, pred_reward = model(obs.reshape(k * n, *shape), rollout.actions.reshape(-1))
    squared = (pred_next - next_obs.reshape(k * n, *shape)).pow(2).flatten(1).sum(1)
    transition = float(squared.mean())  # L_T: summed over the grid, mean over samples
    reward = float((pred_reward - rollout.rewards.reshape(-1)).pow(2).mean())
    c_t = 2.0
    expected = (c_t * transition + reward if objective == "paper"
                else c_t * (transition / (10 * 10 * 4) + reward))
    trainer = DynamicsModelTrainer(model, epochs=1, minibatches=1, loss_coef=c_t,
                                   objective=objective, seed=0)
    assert trainer.fit(rollout) == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="unknown objective 'reward'"):
        DynamicsModelTrainer(model, objective="reward")


# --------------------------------------------------------------------- through the config
def test_the_config_reaches_the_learners_wrapper() -> None:
    cfg = config_mod.resolve("minatar-pome", [
        "env.num_envs=2", "ppo.num_steps=8", "ppo.total_timesteps=16",
        "pome.clip_bonus=false", "pome.model_objective=reward_driven",
    ])
    trainer = PPOTrainer(cfg)
    try:
        wrapper = trainer.envs.pome
        assert wrapper.clip_bonus is False
        assert wrapper.trainer.objective == "reward_driven"
        assert wrapper.dynamics_model.detach_reward is False
    finally:
        trainer.close()
    paper = config_mod.resolve("minatar-pome")
    assert (paper.pome.clip_bonus, paper.pome.model_objective) == (True, "paper")


# ----------------------------------------------------------------- the clean critic
def test_the_model_free_returns_by_hand() -> None:
    """The three steps with the unclipped bonus (above): δ = (0.95, −0.05, 0.5), γ = 0.9,
    λ = 1. The plain GAE is Â_3 = 0.5, Â_2 = −0.05 + 0.45 = 0.4, Â_1 = 0.95 + 0.36 = 1.31;
    plus V = 0.5: (1.81, 0.9, 1.0); POME's own returns are (1.36, 0.4, 1.0)."""
    kw = dict(value_fn=lambda s: torch.full((len(s),), 0.5), dynamics_model=StandStill(),
              gamma=0.9, gae_lambda=1.0, alpha=0.5, clip_bonus=False)
    result = compute_pome(three_steps(), **kw)
    torch.testing.assert_close(result.model_free_returns.flatten(), torch.tensor([1.81, 0.9, 1.0]))
    torch.testing.assert_close(result.returns.flatten(), torch.tensor([1.36, 0.4, 1.0]))
    plain = compute_pome(three_steps(), target="model_free", **kw)
    torch.testing.assert_close(plain.returns, result.model_free_returns)
    assert plain.model_free_returns is plain.returns
    info = result.as_info()
    np.testing.assert_allclose(info["model_free_returns"], [[1.81], [0.9], [1.0]], rtol=1e-6)


def test_the_critic_regresses_the_model_free_returns_when_asked() -> None:
    overrides = ["env.num_envs=2", "ppo.num_steps=16", "ppo.total_timesteps=32",
                 "ppo.update_epochs=1", "ppo.num_minibatches=1"]
    seen: dict[str, torch.Tensor] = {}
    for critic in ("paper", "model_free"):
        cfg = config_mod.resolve("cartpole-pome", [*overrides, f"pome.critic_target={critic}"])
        trainer = PPOTrainer(cfg)
        try:
            loss = trainer.ppo_update.minibatch_loss

            def spy(mb, clip, loss=loss, critic=critic):
                seen[critic] = mb["returns"].clone()
                seen[critic + "_adv"] = mb["advantages"].clone()
                return loss(mb, clip)

            trainer.ppo_update.minibatch_loss = spy
            buffers = trainer._new_buffers()
            next_obs = trainer.envs.start(trainer.seeds.env_reset_seed(0))
            trainer._apply_schedules(1)
            _, info = trainer._collect_rollout(next_obs, buffers, EpisodeStats([]),
                                               PhaseTimer(), None)
            pome_info = trainer.envs.pome_info(info)
            trainer.ppo_update(buffers, pome_info, schedules.clip_coef(trainer.cfg, 1))
            # One minibatch: the whole rollout, in the update's order (compared sorted).
            wanted = "returns" if critic == "paper" else "model_free_returns"
            assert sorted(seen[critic].tolist()) == pytest.approx(
                sorted(pome_info[wanted].reshape(-1).tolist()))
            assert sorted(seen[critic + "_adv"].tolist()) == pytest.approx(
                sorted(pome_info["advantages"].reshape(-1).tolist()))
            assert np.abs(pome_info["bonuses"]).max() > 0
            assert not np.allclose(pome_info["returns"], pome_info["model_free_returns"])
        finally:
            trainer.close()
    for name in config_mod.preset_names():
        assert config_mod.resolve(name).pome.critic_target == "paper", name


def test_a_misspelt_critic_target_is_one_line() -> None:
    with pytest.raises(UserError, match=r"pome\.critic_target must be one of 'paper', "):
        config_mod.resolve("minatar-pome", ["pome.critic_target=clean"])


def test_a_misspelt_objective_is_one_line() -> None:
    with pytest.raises(UserError, match="did you mean 'reward_driven'"):
        config_mod.resolve("minatar-pome", ["pome.model_objective=reward_drivn"])


# ------------------------------------------------------------------- the SB3 callback
@pytest.mark.usefixtures("sb3_logs_in_tmp_path")
def test_the_sb3_callback_takes_both_options() -> None:
    sb3 = pytest.importorskip("stable_baselines3")
    from wrappers.sb3 import PomeCallback

    with pytest.raises(TypeError, match="clip_bonus must be a bool"):
        PomeCallback(clip_bonus="no")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown model_objective"):
        PomeCallback(model_objective="reward")
    callback = PomeCallback(model_objective="reward_driven", seed=0)
    model = sb3.PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=1)
    model.learn(64, callback=callback)
    assert callback.trainer.objective == "reward_driven"
    assert callback.dynamics_model.detach_reward is False

    class FarOff(torch.nn.Module):
        """Predicts states far from the true ones, so that ε is large and the clip would bind."""

        def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
            return 5.0 * obs + 1.0, 20.0 * obs.sum(dim=1)

    callback = PomeCallback(alpha=0.5, clip_bonus=False, dynamics_model=FarOff(), seed=0)
    model = sb3.PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, n_epochs=1, seed=1)
    model.learn(64, callback=callback)
    result = callback.last_result
    valid = result.valid
    expected = 0.5 * (result.discrepancies - result.discrepancy_median)
    torch.testing.assert_close(result.bonuses[valid], expected[valid])
    assert result.clip_share > 0  # the clip would have bound somewhere, and did not
