"""ppo2's protocol in the learner: fp32 values and logits under bf16 autocast, the clip range
annealed with the learning rate, the paper presets' ppo2 settings and episode cap, and a signal
in a rollout's last step that checkpoints the whole iteration."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from pome_cli.envs.factory import episode_frame_cap
from pome_cli.learning import schedules
from pome_cli.learning.agents import build_agent
from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.run_logger import RunLogger
from pome_cli.runs.runtime import StopFlag


# ----------------------------------------------------------------------------- fp32 values
def test_values_and_logits_are_float32_under_bf16_autocast() -> None:
    """Under autocast only the convolutions run in bf16; V is computed in float32 from them."""
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    torch.manual_seed(0)
    agent = build_agent(space, gym.spaces.Discrete(4))
    obs = torch.randint(0, 256, (16, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        logits, value = agent(obs)
        v_only = agent.get_value(obs)
        conv = agent.trunk[0](obs.to(torch.bfloat16))
        all_bf16 = agent.critic(agent.trunk[1:](conv)).squeeze(-1)
    assert logits.dtype == value.dtype == v_only.dtype == torch.float32
    with torch.no_grad():
        reference = agent.critic(agent.trunk[1:](conv.float())).squeeze(-1)
    torch.testing.assert_close(value, reference, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(v_only, reference, rtol=1e-6, atol=1e-6)
    assert all_bf16.dtype == torch.bfloat16
    assert not torch.equal(all_bf16.float(), reference)  # the bf16 head would round V


# ----------------------------------------------------------------------------- clip schedule
def test_clip_range_is_annealed_with_the_learning_rate(tmp_path: Path) -> None:
    cfg = config_mod.resolve(
        "cartpole-ppo",
        ["ppo.clip_schedule=linear", "ppo.clip_coef=0.2", "env.num_envs=2", "ppo.num_steps=8",
         "ppo.total_timesteps=64"],
    )
    trainer = PPOTrainer(cfg)
    logger = RunLogger(tmp_path, config=config_mod.to_dict(cfg), run_name="t", track=False)
    try:
        trainer.train(tmp_path, logger)
    finally:
        logger.close()
        trainer.close()
    import csv

    with (tmp_path / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    clip = [float(r["charts/clip_coef"]) for r in rows]
    lr = [float(r["charts/learning_rate"]) for r in rows]
    assert clip == pytest.approx([0.2 * (1 - i / 4) for i in range(4)])
    assert [c / 0.2 for c in clip] == pytest.approx([x / cfg.ppo.learning_rate for x in lr])
    constant = config_mod.resolve("cartpole-ppo", ["ppo.total_timesteps=64", "env.num_envs=2",
                                                   "ppo.num_steps=8"])
    t2 = PPOTrainer(constant)
    try:
        assert [schedules.clip_coef(t2.cfg, i) for i in (1, 2, 4)] == [constant.ppo.clip_coef] * 3
    finally:
        t2.close()


@pytest.mark.parametrize("preset", ["atari-ppo", "atari-decay", "atari-nondecay",
                                    "atari-model-based"])
def test_paper_presets_use_the_ppo2_protocol(preset: str) -> None:
    cfg = config_mod.resolve(preset)
    assert cfg.ppo.clip_schedule == "linear" and cfg.ppo.clip_coef == 0.1
    assert cfg.env.fire_on_life_loss is True
    assert cfg.env.max_episode_frames is None
    assert episode_frame_cap("seaquest", cfg.env.max_episode_frames) == 400_000
    assert episode_frame_cap("space_invaders", cfg.env.max_episode_frames) == 300_000
    assert episode_frame_cap("space_invaders", 1000) == 1000


# ----------------------------------------------------------- a signal in the last step
def test_a_signal_in_the_last_step_checkpoints_an_iteration_boundary(tmp_path: Path) -> None:
    """The wrapper trains its model in the last step: the checkpoint must include that
    iteration (its agent update too), not the model of the next iteration with the counters
    of the previous one."""
    cfg = config_mod.resolve("cartpole-pome", ["env.num_envs=2", "ppo.num_steps=8",
                                               "ppo.total_timesteps=160"])
    trainer = PPOTrainer(cfg)
    stop = StopFlag()
    wrapper = trainer.envs.pome
    original = wrapper._finish_rollout
    calls = {"n": 0}

    def finish(info: Any) -> dict[str, Any]:
        out = original(info)
        calls["n"] += 1
        if calls["n"] == 2:
            stop.signum = 15  # as SIGTERM would, while the model has just been trained
        return out

    wrapper._finish_rollout = finish  # type: ignore[method-assign]
    logger = RunLogger(tmp_path, config=config_mod.to_dict(cfg), run_name="t", track=False)
    try:
        result = trainer.train(tmp_path, logger, stop=stop)
    finally:
        logger.close()
    assert result.status == "interrupted" and result.iteration == 2
    state = load_checkpoint(tmp_path / "checkpoints" / "latest.pt")
    assert state["iteration"] == 2 and state["global_step"] == 32
    for key, value in wrapper.dynamics_model.state_dict().items():
        torch.testing.assert_close(state["wrapper"]["dynamics_model"][key], value)
    for key, value in trainer.agent.state_dict().items():
        torch.testing.assert_close(state["agent"][key], value)
    trainer.close()
