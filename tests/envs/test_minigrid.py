"""MiniGrid, the sparse-reward family: its ids, its envs (``ImgObsWrapper``, SAME_STEP, time-outs
as truncations, success), rl-starter-files' ``ACModel``, the binary planes of its view, and
the one line without the extra."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from torch import nn

from pome_cli.envs.factory import make_envs, resolve_env
from pome_cli.envs.minigrid_planes import MINIGRID_PLANES, minigrid_planes
from pome_cli.learning.agents import build_agent, check_spaces
from pome_cli.learning.episodes import EpisodeStats
from pome_cli.runs import config as config_mod
from pome_cli.runs.config import EnvConfig
from pome_cli.runs.env_ids import canonical_env_id, env_family
from pome_cli.runs.errors import UserError
from pome_cli.runs.run_logger import RunLogger
from tests.helpers import pome_in_process

needs_minigrid = pytest.mark.skipif(importlib.util.find_spec("minigrid") is None,
                                    reason='needs pip install -e ".[minigrid]"')

VIEW = spaces.Box(0, 255, (7, 7, 3), np.uint8)
"""``ImgObsWrapper``'s observation space."""

# minigrid's actions
LEFT, RIGHT, FORWARD = 0, 1, 2


@needs_minigrid
def test_minigrid_ids_are_the_minigrid_family() -> None:
    assert env_family("MiniGrid-DoorKey-5x5-v0") == "minigrid"
    assert canonical_env_id("MiniGrid-DoorKey-5x5-v0") == "MiniGrid-DoorKey-5x5-v0"
    spec = resolve_env("MiniGrid-DoorKey-5x5-v0")
    assert (spec.family, spec.id) == ("minigrid", "MiniGrid-DoorKey-5x5-v0")
    assert resolve_env("BabyAI-GoToRedBall-v0").family == "minigrid"  # by its entry point


@needs_minigrid
def test_the_family_check_knows_minigrid() -> None:
    with pytest.raises(UserError) as other:
        config_mod.resolve("cartpole-ppo", options={"env.id": "MiniGrid-DoorKey-5x5-v0"})
    assert "MiniGrid-DoorKey-5x5-v0 is a MiniGrid env" in str(other.value)
    assert "presets for MiniGrid envs: minigrid-ppo" in str(other.value)
    with pytest.raises(UserError) as own:
        config_mod.resolve("minigrid-ppo", options={"env.id": "CartPole-v1"})
    assert "preset 'minigrid-ppo' is for MiniGrid envs" in str(own.value)
    assert config_mod.resolve("minigrid-ppo").env.id == "MiniGrid-DoorKey-5x5-v0"


@needs_minigrid
@pytest.mark.parametrize("typo", ["MiniGrid-DoorKey-5x5-v1", "MiniGrid-DoorKye-5x5-v0",
                                  "MiniGird-DoorKey-5x5-v0"])
def test_did_you_mean_knows_minigrid_ids(typo: str) -> None:
    with pytest.raises(UserError) as caught:
        resolve_env(typo)
    assert "did you mean 'MiniGrid-DoorKey-5x5-v0'" in str(caught.value).replace('"', "'")


@needs_minigrid
def test_each_sub_env_gets_the_image_view_under_same_step_autoreset() -> None:
    from minigrid.wrappers import ImgObsWrapper

    envs, spec = make_envs(EnvConfig(id="MiniGrid-DoorKey-5x5-v0", num_envs=3))
    try:
        assert spec.family == "minigrid"
        assert all(isinstance(env, ImgObsWrapper) for env in envs.unwrapped.envs)
        assert envs.single_observation_space == VIEW
        assert AutoresetMode(envs.metadata["autoreset_mode"]) == AutoresetMode.SAME_STEP
        obs, _ = envs.reset(seed=0)
        assert obs.shape == (3, 7, 7, 3) and obs.dtype == np.uint8
    finally:
        envs.close()


def _play(envs: Any, actions: list[int]) -> tuple[Any, ...]:
    for action in actions:
        step = envs.step(np.array([action]))
    return step


@needs_minigrid
def test_a_time_out_is_a_truncation_and_no_success() -> None:
    envs, _ = make_envs(EnvConfig(id="MiniGrid-Empty-5x5-v0", num_envs=1))
    try:
        envs.reset(seed=0)
        max_steps = envs.unwrapped.envs[0].unwrapped.max_steps  # 4 · 5² = 100
        _, reward, terminated, truncated, info = _play(envs, [LEFT] * max_steps)
        assert truncated[0] and not terminated[0] and reward[0] == 0.0
        assert info["_episode"][0] and info["episode"]["l"][0] == max_steps
        assert not info["episode"]["s"][0]
    finally:
        envs.close()


@needs_minigrid
def test_reaching_the_goal_terminates_with_minigrid_s_reward_and_is_a_success() -> None:
    envs, _ = make_envs(EnvConfig(id="MiniGrid-Empty-5x5-v0", num_envs=1))
    try:
        envs.reset(seed=0)  # the agent at (1, 1) facing right, the goal at (3, 3)
        _, reward, terminated, truncated, info = _play(
            envs, [FORWARD, FORWARD, RIGHT, FORWARD, FORWARD])
        assert terminated[0] and not truncated[0]
        assert reward[0] == pytest.approx(1 - 0.9 * 5 / 100)
        assert info["episode"]["r"][0] == pytest.approx(1 - 0.9 * 5 / 100)
        assert info["episode"]["s"][0]
    finally:
        envs.close()


def test_episodes_csv_has_the_success_column_only_where_the_env_reports_it(
    tmp_path: Path,
) -> None:
    info = {"_episode": np.array([True, True, False]),
            "episode": {"r": np.array([0.82, 0.0, 0.0]), "l": np.array([50, 250, 0]),
                        "s": np.array([True, False, False])}}
    games: list[tuple[Any, ...]] = []
    for name in ("minigrid", "cartpole"):
        (tmp_path / name).mkdir()
    logger = RunLogger(tmp_path / "minigrid", config={}, run_name="t", tensorboard=False,
                       success_column=True)
    stats = EpisodeStats([logger.log_episode, lambda *game: games.append(game)])
    stats.record(info, global_step=2048)
    logger.close()
    assert (tmp_path / "minigrid" / "episodes.csv").read_text() == (
        "global_step,score,length,success\n2048,0.82,50,1\n2048,0.0,250,0\n")
    assert games == [(2048, 0.82, 50, True), (2048, 0.0, 250, False)]
    assert stats.successes == [True, False]
    # The other families' files keep their three columns.
    plain = RunLogger(tmp_path / "cartpole", config={}, run_name="t", tensorboard=False)
    EpisodeStats([plain.log_episode]).record(
        {"_episode": np.array([True]), "episode": {"r": np.array([9.0]), "l": np.array([9])}},
        global_step=8)
    plain.close()
    assert (tmp_path / "cartpole" / "episodes.csv").read_text() == (
        "global_step,score,length\n8,9.0,9\n")


def _reference_acmodel(num_actions: int) -> nn.Module:
    """rl-starter-files' ``ACModel`` (model.py) without memory or text, layer for layer."""

    class ACModel(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.image_conv = nn.Sequential(
                nn.Conv2d(3, 16, (2, 2)), nn.ReLU(), nn.MaxPool2d((2, 2)),
                nn.Conv2d(16, 32, (2, 2)), nn.ReLU(), nn.Conv2d(32, 64, (2, 2)), nn.ReLU())
            self.actor = nn.Sequential(nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, num_actions))
            self.critic = nn.Sequential(nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))

        def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            x = image.transpose(1, 3).transpose(2, 3)
            x = self.image_conv(x).reshape(image.shape[0], -1)
            return self.actor(x), self.critic(x).squeeze(1)

    return ACModel()


def test_the_minigrid_view_reaches_rl_starter_files_acmodel() -> None:
    agent = build_agent(VIEW, spaces.Discrete(7), family="minigrid")
    reference = _reference_acmodel(7)
    assert sum(p.numel() for p in agent.parameters()) == sum(
        p.numel() for p in reference.parameters()) == 19_384
    convs = [m for m in agent.trunk if isinstance(m, nn.Conv2d)]
    reference.image_conv.load_state_dict(nn.Sequential(
        convs[0], nn.ReLU(), nn.MaxPool2d(2), convs[1], nn.ReLU(), convs[2]).state_dict())
    reference.actor.load_state_dict(agent.actor.state_dict())
    reference.critic.load_state_dict(agent.critic.state_dict())
    # Raw indices as float, not scaled: the agent reads the uint8 view as rl-starter-files does.
    view = torch.from_numpy(np.random.default_rng(0).integers(0, 11, (5, 7, 7, 3), np.uint8))
    logits, values = agent(view)
    want_logits, want_values = reference(view.float())
    torch.testing.assert_close(logits, want_logits)
    torch.testing.assert_close(values, want_values)
    torch.testing.assert_close(agent.get_value(view), want_values)
    # rl-starter-files' init_params: every linear row of unit norm, biases 0.
    for layer in (*agent.actor, *agent.critic):
        if isinstance(layer, nn.Linear):
            torch.testing.assert_close(layer.weight.norm(dim=1),
                                       torch.ones(layer.out_features))
            assert not layer.bias.any()


def test_without_the_family_the_view_is_refused_as_small_frames() -> None:
    with pytest.raises(ValueError, match="at least 36x36"):
        check_spaces(VIEW, spaces.Discrete(7))
    with pytest.raises(ValueError, match="at least 5x5"):
        check_spaces(spaces.Box(0, 255, (4, 4, 3), np.uint8), spaces.Discrete(7),
                     family="minigrid")


def test_the_view_as_twenty_binary_planes() -> None:
    rng = np.random.default_rng(1)
    view = np.stack([rng.integers(0, n, (4, 7, 7)) for n in (11, 6, 3)], -1).astype(np.uint8)
    planes = minigrid_planes(view)
    assert planes.shape == (4, 7, 7, MINIGRID_PLANES) == (4, 7, 7, 20)
    assert planes.dtype == bool and (planes.sum(-1) == 3).all()
    np.testing.assert_array_equal(planes[..., :11].argmax(-1), view[..., 0])
    np.testing.assert_array_equal(planes[..., 11:17].argmax(-1), view[..., 1])
    np.testing.assert_array_equal(planes[..., 17:].argmax(-1), view[..., 2])
    # A locked (2) yellow (4) door (4): planes 4, 11 + 4 and 17 + 2.
    door = minigrid_planes(np.array([4, 4, 2], np.uint8))
    assert np.flatnonzero(door).tolist() == [4, 15, 19]
    with pytest.raises(ValueError, match=r"channel 2 holds indices 0\.\.2, got 3"):
        minigrid_planes(np.array([[10, 0, 3]], np.uint8))  # an agent's direction
    with pytest.raises(ValueError, match="3 channels"):
        minigrid_planes(np.zeros((7, 7, 4), np.uint8))


@needs_minigrid
def test_the_plane_sizes_are_minigrid_s_index_tables() -> None:
    from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX

    from pome_cli.envs.minigrid_planes import MINIGRID_CHANNEL_SIZES

    assert (len(OBJECT_TO_IDX), len(COLOR_TO_IDX), len(STATE_TO_IDX)) == MINIGRID_CHANNEL_SIZES


def test_a_minigrid_id_without_the_extra_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "minigrid", None)  # import minigrid raises ImportError
    with pytest.raises(UserError) as caught:
        resolve_env("MiniGrid-DoorKey-5x5-v0")
    assert str(caught.value) == ('MiniGrid-DoorKey-5x5-v0 needs MiniGrid, which is not '
                                 'installed: pip install -e ".[minigrid]" (in the pome checkout)')
    run_dir = tmp_path / "run"
    code, _, err = pome_in_process("run", "--preset", "minigrid-ppo", "--run-dir", str(run_dir))
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, err
    assert 'pip install -e ".[minigrid]"' in lines[0]
    assert not run_dir.exists()
