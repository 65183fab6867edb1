"""Every id of Gymnasium's registry either trains or is refused in one line.

The walk runs ``pome run`` in this process (the CLI's own code path, without a subprocess's
start-up) on each registered id (Gymnasium's own, ale-py's, MinAtar's and minigrid's), with a
preset for ``Discrete`` actions (``cartpole-pome``) and one for ``Box`` actions
(``mujoco-pome``), both POME presets so that the wrapper's default dynamics model is built
too, and
``allow_family_mismatch=true`` so that every pairing reaches the learner. Each run either
trains one iteration of 8 steps (exit 0: ``metrics.csv``'s one row and ``final.pt``) or is
refused in one line (exit 2, ``error: ...``, no traceback, no run directory); either way the
envs it built are closed. An id whose package is not installed (Box2D, JAX, shimmy, the
mujoco-py of the v2/v3 MuJoCo ids) is walked too: its refusal names what is missing.

What the default suite walks (about 20 s): every id except the MuJoCo ones (Hopper's v3, v4
and v5 stand for them: the other MuJoCo ids are the same code path with other sizes) and
ale-py's 352 (every one is a spelling of an Atari game, one code path: ``ALE/Pong-v5`` stands
for them), two of MinAtar's ten and one of minigrid's (``MiniGrid-DoorKey-5x5-v0``: its
``MiniGrid-*`` and ``BabyAI-*`` ids are one code path, ``ImgObsWrapper``'s 7×7×3 view). ``-m
slow`` walks every MuJoCo, MinAtar and minigrid id and a second Atari spelling. The runs use
``model_fit=inline`` and ``compile=none``: the model fit's process and ``torch.compile`` take
no part in which spaces the learner takes.

Spaces no registered env has (``Dict``, ``Text``, small frames, ``Discrete`` actions that do
not start at 0, ...) are walked on toy envs of those spaces.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from pome_cli.learning import learner
from pome_cli.runs.env_ids import atari_rom_id, entry_point_family
from tests.helpers import pome_in_process

gym.register_envs(ale_py)
try:
    import minatar.gym as minatar_gym
except ImportError:  # the [minatar] extra: its ids are walked where it is installed
    minatar_gym = None
if minatar_gym is not None and "MinAtar/Breakout-v1" not in gym.registry:
    minatar_gym.register_envs()
try:  # the [minigrid] extra: importing it registers its ids, walked where it is installed
    import minigrid
except ImportError:
    minigrid = None

PRESETS = ("cartpole-pome", "mujoco-pome")
"""A preset made for ``Discrete`` actions and one made for ``Box`` actions."""

TINY = ["--total-timesteps", "8", "allow_family_mismatch=true", "env.num_envs=1",
        "ppo.num_steps=8", "ppo.num_minibatches=2", "ppo.update_epochs=1",
        "pome.model_epochs=1", "pome.model_minibatches=2", "model_fit=inline", "compile=none"]
"""One iteration of 8 steps, one epoch of two minibatches."""

ATARI_DEFAULT, ATARI_SLOW = "ALE/Pong-v5", "BreakoutNoFrameskip-v4"
MUJOCO_DEFAULT = ("Hopper-v3", "Hopper-v4", "Hopper-v5")
MINATAR_DEFAULT = ("MinAtar/Breakout-v1", "MinAtar/Asterix-v0")
MINIGRID_DEFAULT = "MiniGrid-DoorKey-5x5-v0"

KNOWN: dict[str, tuple[str, str]] = {
    "CartPole-v1": ("trained", "trained"),
    "Pendulum-v1": ("trained", "trained"),
    "Hopper-v5": (("trained",) * 2 if importlib.util.find_spec("mujoco") is not None
                  else ("needs MuJoCo",) * 2),
    "Blackjack-v1": ("Tuple(Discrete(32), Discrete(11), Discrete(2))",) * 2,
    "FrozenLake-v1": ("supports Box observations only, got Discrete(16)",) * 2,
    "Hopper-v3": ("moved to the gymnasium-robotics project",) * 2,
    "phys2d/CartPole-v1": ("No module named 'jax'",) * 2,
    ATARI_DEFAULT: ("trained", "observation normalisation needs 1-d float observations"),
}
if minigrid is not None:
    KNOWN[MINIGRID_DEFAULT] = ("the default dynamics model cannot handle observations of shape "
                               "(7, 7, 3)", "observation normalisation needs 1-d float")
"""Outcomes the walk must find where it walks these ids (``cartpole-pome``'s, then
``mujoco-pome``'s): ``trained``, or a part of the refusal's line."""


def _ale(env_id: str) -> bool:
    return entry_point_family(gym.registry[env_id].entry_point) == "atari"


def _walked() -> list[Any]:
    """Every id the walk takes, those beyond the default suite's marked ``slow``."""
    params: list[Any] = []
    for env_id in sorted(gym.registry):
        family = entry_point_family(gym.registry[env_id].entry_point)
        if family == "atari" and env_id not in (ATARI_DEFAULT, ATARI_SLOW):
            continue
        slow = (env_id == ATARI_SLOW
                or (family == "mujoco" and env_id not in MUJOCO_DEFAULT)
                or (family == "minatar" and env_id not in MINATAR_DEFAULT)
                or (family == "minigrid" and env_id != MINIGRID_DEFAULT))
        params.append(pytest.param(env_id, marks=pytest.mark.slow) if slow else env_id)
    return params


def walk_one(env_id: str, preset: str, run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """``pome run`` of ``preset`` on ``env_id`` for one iteration: ``"trained"``, or the
    refusal's one line; fails the test on anything else and on envs left open."""
    built: list[Any] = []
    real = learner.make_envs

    def make_envs(*args: Any, **kwargs: Any) -> Any:
        envs, spec = real(*args, **kwargs)
        built.append(envs)
        return envs, spec

    with monkeypatch.context() as patch:
        patch.setattr(learner, "make_envs", make_envs)
        code, _, err = pome_in_process("run", "--preset", preset, "--env", env_id,
                                       "--run-dir", str(run_dir), *TINY)
    assert all(envs.unwrapped.closed for envs in built), f"{env_id}: envs left open"
    what = f"{preset} on {env_id}: exit {code}\n{err}"
    assert "Traceback" not in err, what
    if code == 0:
        assert len((run_dir / "metrics.csv").read_text().splitlines()) == 2, what
        assert (run_dir / "checkpoints" / "final.pt").is_file(), what
        return "trained"
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), what
    assert not run_dir.exists(), f"{what}: the refused run left {run_dir}"
    return lines[0]


@pytest.mark.parametrize("env_id", _walked())
def test_every_registered_id_trains_or_is_refused_in_one_line(
    env_id: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    outcomes = tuple(walk_one(env_id, preset, tmp_path / preset, monkeypatch)
                     for preset in PRESETS)
    if env_id in KNOWN:
        for outcome, expected in zip(outcomes, KNOWN[env_id], strict=True):
            assert expected in outcome, (env_id, outcomes)


def test_the_walk_takes_every_kind_of_registered_id() -> None:
    """The default walk holds Gymnasium's own ids (all but most MuJoCo ones), MinAtar's and an
    Atari game; every ale-py id is an Atari game's spelling, so that one stands for them."""
    walked = {param for param in _walked() if isinstance(param, str)}  # not marked slow
    assert set(KNOWN) <= walked
    assert all(atari_rom_id(env_id) is not None for env_id in gym.registry if _ale(env_id))
    families = {entry_point_family(gym.registry[env_id].entry_point) for env_id in walked}
    assert {"atari", "mujoco", "classic_control", None} <= families
    assert minatar_gym is None or "minatar" in families
    assert minigrid is None or "minigrid" in families


# ---------------------------------------------------------------- spaces of toy envs
class SpaceEnv(gym.Env):
    """An env of the given spaces that returns their samples (never ends)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> Any:
        return self.observation_space.sample(), 0.0, False, False, {}


VECTOR = spaces.Box(-1, 1, (3,), np.float32)
TOY_SPACES: dict[str, tuple[spaces.Space, spaces.Space, str]] = {
    "Dict": (spaces.Dict({"a": VECTOR}), spaces.Discrete(2), "got Dict("),
    "Tuple": (spaces.Tuple((VECTOR, VECTOR)), spaces.Discrete(2), "got Tuple("),
    "Text": (spaces.Text(5), spaces.Discrete(2), "got Text("),
    "Sequence": (spaces.Sequence(VECTOR), spaces.Discrete(2), "got Sequence("),
    "Graph": (spaces.Graph(VECTOR, spaces.Discrete(2)), spaces.Discrete(2), "got Graph("),
    "MultiBinaryObs": (spaces.MultiBinary(4), spaces.Discrete(2), "got MultiBinary(4)"),
    "MatrixObs": (spaces.Box(-1, 1, (3, 4), np.float32), spaces.Discrete(2),
                  "got shape (3, 4)"),
    "ScalarObs": (spaces.Box(-1, 1, (), np.float32), spaces.Discrete(2), "got shape ()"),
    "SmallFrames": (spaces.Box(0, 255, (6, 6, 3), np.uint8), spaces.Discrete(2),
                    "at least 36x36, got shape (6, 6, 3)"),
    "ThinGrid": (spaces.Box(0, 1, (2, 8, 4), np.float32), spaces.Discrete(2),
                 "at least 3x3, got shape (2, 8, 4)"),
    "ActionsFrom1": (VECTOR, spaces.Discrete(3, start=1), "got Discrete(3, start=1)"),
    "MultiBinaryActions": (VECTOR, spaces.MultiBinary(3), "got MultiBinary(3)"),
    "TupleActions": (VECTOR, spaces.Tuple((spaces.Discrete(2),)), "got Tuple(Discrete(2))"),
}
"""Spaces the learner does not take, and a part of each refusal's line."""


@pytest.mark.parametrize("name", sorted(TOY_SPACES))
def test_spaces_the_learner_does_not_take_are_one_line(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    obs, act, says = TOY_SPACES[name]
    env_id = f"PomeTest/{name}-v0"
    monkeypatch.setitem(gym.registry, env_id,
                        EnvSpec(env_id, entry_point=lambda: SpaceEnv(obs, act)))
    for preset in PRESETS:
        line = walk_one(env_id, preset, tmp_path / preset, monkeypatch)
        assert line.startswith(f"error: PomeTest-{name}-v0: ") and says in line, line
