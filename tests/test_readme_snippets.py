"""The README's three ways into your own code run as a newcomer would paste them.

Each ``python`` block of the README's "POME in your own code" runs in a namespace that holds
what the snippet leaves to the reader: ``agent`` (the CleanRL-style agent of
``examples/ppo_with_pome.py``) and, for the core's snippet, a rollout's time-major tensors.
The SB3 snippet runs one rollout instead of 100k steps.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _snippets() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## POME in your own code", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def _agent(envs: gym.vector.VectorEnv) -> Any:
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from ppo_with_pome import Agent
    finally:
        sys.path.remove(str(ROOT / "examples"))
    torch.manual_seed(0)
    return Agent(envs)


def test_the_readme_has_the_three_ways_in() -> None:
    snippets = _snippets()
    assert len(snippets) == 3
    assert "PomeVectorWrapper" in snippets[0]
    assert "compute_pome" in snippets[1]
    assert "PomeCallback" in snippets[2]


def test_the_wrapper_snippet_runs_and_gives_advantages() -> None:
    envs = gym.make_vec("CartPole-v1", num_envs=4)
    namespace: dict[str, Any] = {"torch": torch, "agent": _agent(envs)}
    envs.close()
    exec(_snippets()[0], namespace)
    advantages, returns = namespace["advantages"], namespace["returns"]
    assert np.shape(advantages) == (128, 4) and np.shape(returns) == (128, 4)
    assert np.isfinite(np.asarray(advantages)).all()
    namespace["envs"].close()


def test_the_core_snippet_runs_on_a_rollout_of_tensors() -> None:
    k, n = 16, 4
    envs = gym.make_vec("CartPole-v1", num_envs=n)
    agent = _agent(envs)
    generator = torch.Generator().manual_seed(0)
    obs = torch.randn(k, n, 4, generator=generator)
    next_obs = obs + 0.01 * torch.randn(k, n, 4, generator=generator)
    with torch.no_grad():
        values = agent.get_value(obs).squeeze(-1)
    terminated = torch.zeros(k, n, dtype=torch.bool)
    terminated[7, 1] = True
    namespace: dict[str, Any] = {
        "envs": envs, "agent": agent, "b_obs": obs, "b_true_next_obs": next_obs,
        "b_actions": torch.randint(0, 2, (k, n), generator=generator),
        "b_rewards": torch.ones(k, n), "b_terminated": terminated,
        "b_truncated": torch.zeros(k, n, dtype=torch.bool),
        "b_valid": torch.ones(k, n, dtype=torch.bool), "b_values": values,
    }
    exec(_snippets()[1], namespace)
    result = namespace["result"]
    assert result.advantages.shape == (k, n)
    assert torch.isfinite(result.advantages).all()
    # The bonus of every sample stays within the clip ±α|δ| (α = 0.1 in the snippet).
    assert (result.bonuses.abs() <= 0.1 * result.td_errors.abs() + 1e-6).all()
    envs.close()


def test_the_sb3_snippet_runs_one_rollout() -> None:
    pytest.importorskip("stable_baselines3")
    code = _snippets()[2].replace("100_000", "256").replace("verbose=1", "verbose=0")
    assert "256" in code
    namespace: dict[str, Any] = {}
    exec(code, namespace)
    assert namespace["model"].num_timesteps >= 256
