"""The preset-family refusal suggests presets whose actions fit the env: for a classic-control
env of ``Box`` actions (Pendulum-v1, MountainCarContinuous-v0), which the CartPole presets
(``Discrete`` actions) are not made for, the MuJoCo presets and the override that runs one of
them there."""

from __future__ import annotations

from typing import Any

import pytest

from pome_cli.cli import run_command
from pome_cli.runs import config as C
from tests.helpers import pome_in_process

MUJOCO = "mujoco-decay, mujoco-pome, mujoco-ppo"


@pytest.fixture
def nothing_is_built(monkeypatch: pytest.MonkeyPatch) -> None:
    """``pome run`` fails the test if it gets as far as building a trainer (envs, models)."""
    def built(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a PPOTrainer was built")

    monkeypatch.setattr(run_command, "PPOTrainer", built)


def refusal(preset: str, env_id: str) -> str:
    """The one ``error:`` line of ``pome run --preset PRESET --env ENV_ID --dry-run``."""
    code, _, err = pome_in_process("run", "--preset", preset, "--env", env_id, "--dry-run")
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, err)
    return lines[0]


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_a_continuous_classic_control_env_gets_the_mujoco_presets(
    env_id: str, nothing_is_built: None
) -> None:
    assert refusal("atari-ppo", env_id) == (
        f"error: preset 'atari-ppo' is for Atari games, but {env_id} is a classic-control env "
        "with Box actions; the presets for classic-control envs (cartpole-pome, cartpole-ppo) "
        f"are made for Discrete actions; presets for Box actions: {MUJOCO} (MuJoCo envs); "
        f"to run one of them on {env_id}, set allow_family_mismatch=true")


def test_a_mujoco_preset_there_is_told_the_override_that_runs_it(nothing_is_built: None) -> None:
    line = refusal("mujoco-pome", "Pendulum-v1")
    assert "presets for classic-control envs: cartpole" not in line
    assert line.endswith(f"presets for Box actions: {MUJOCO} (MuJoCo envs); to run it anyway, "
                         "set allow_family_mismatch=true")


def test_a_discrete_classic_control_env_still_gets_the_cartpole_presets(
    nothing_is_built: None,
) -> None:
    assert refusal("mujoco-ppo", "Acrobot-v1") == (
        "error: preset 'mujoco-ppo' is for MuJoCo envs, but Acrobot-v1 is a classic-control env; "
        "presets for classic-control envs: cartpole-pome, cartpole-ppo; to run it anyway, set "
        "allow_family_mismatch=true")


def test_the_named_override_runs_a_mujoco_preset_there() -> None:
    cfg = C.resolve("mujoco-ppo", ["allow_family_mismatch=true"], {"env.id": "Pendulum-v1"})
    assert (cfg.env.id, cfg.allow_family_mismatch) == ("Pendulum-v1", True)
    code, out, err = pome_in_process("run", "--preset", "mujoco-ppo", "--env", "Pendulum-v1",
                                     "--dry-run", "allow_family_mismatch=true")
    assert code == 0, err
    assert "actions Box(1,) [-2, 2]" in out


def test_reading_an_out_of_date_ids_actions_prints_nothing_more(pome: Any) -> None:
    """The refusal builds one env to read its actions: Gymnasium's warning for an out-of-date
    id (CartPole-v0) is not printed beside the one line (a subprocess: pytest would catch it)."""
    proc = pome("run", "--preset", "mujoco-ppo", "--env", "CartPole-v0", "--dry-run")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: preset 'mujoco-ppo' is for MuJoCo envs, but CartPole-v0 is a classic-control "
        "env; presets for classic-control envs: cartpole-pome, cartpole-ppo; to run it anyway, "
        "set allow_family_mismatch=true"]
