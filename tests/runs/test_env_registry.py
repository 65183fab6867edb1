"""Every id in Gymnasium's registry keeps its meaning: an env id changes only from one Atari
spelling of a game to that game's canonical name, never into another env.

The walk covers the whole registry (Gymnasium's own envs, ale-py's, MinAtar's and MiniGrid's
when they are installed) without building an env: for each id, :func:`canonical_env_id` (what
a config stores), :func:`env_family` (what a preset's family is checked against) and
:func:`resolve_env` (what is built) must agree with the id's registry entry.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from typing import Any

import ale_py
import gymnasium as gym
import pytest

from pome_cli.envs.factory import resolve_env
from pome_cli.runs import config as C
from pome_cli.runs.env_ids import (
    atari_rom_id,
    canonical_env_id,
    display_atari,
    env_family,
)
from tests.helpers import generous

gym.register_envs(ale_py)
try:
    import minatar.gym as minatar_gym
except ImportError:  # the [minatar] extra: its ids are walked where it is installed
    minatar_gym = None
if minatar_gym is not None and "MinAtar/Breakout-v1" not in gym.registry:
    minatar_gym.register_envs()
with contextlib.suppress(ImportError):  # the [minigrid] extra: importing it registers its ids
    import minigrid  # noqa: F401


def registry_family(entry_point: Any) -> str | None:
    """The family an entry point's module says, written out here (not the code's own)."""
    where = entry_point if isinstance(entry_point, str) else (
        f"{entry_point.__module__}:{entry_point.__qualname__}")
    if where.startswith("ale_py"):
        return "atari"
    if where.startswith("minatar"):
        return "minatar"
    if where.startswith("minigrid"):
        return "minigrid"
    if where.startswith("gymnasium.envs.mujoco") or "mujoco_py" in where:
        return "mujoco"
    if where.startswith("gymnasium.envs.classic_control"):
        return "classic_control"
    return None


def test_every_registered_id_keeps_its_meaning() -> None:
    wrong: list[str] = []
    families: dict[str | None, int] = {}
    for env_id, spec in sorted(gym.registry.items()):
        family = registry_family(spec.entry_point)
        families[family] = families.get(family, 0) + 1
        canonical = canonical_env_id(env_id)
        if family == "atari":
            rom = spec.kwargs["game"]
            if canonical != display_atari(rom) or atari_rom_id(canonical) != rom:
                wrong.append(f"{env_id} (ROM {rom}) is stored as {canonical!r}")
            built = resolve_env(canonical)
            if (built.family, built.name) != ("atari", rom):
                wrong.append(f"{env_id} builds {built.family} {built.name}")
        else:
            if canonical != env_id:
                wrong.append(f"{env_id} ({spec.entry_point}) is stored as {canonical!r}")
            if atari_rom_id(env_id) is not None:
                wrong.append(f"{env_id} ({spec.entry_point}) reads as ROM {atari_rom_id(env_id)}")
            built = resolve_env(canonical)
            expected = family if family in ("minatar", "minigrid") else "gym"
            if (built.family, built.name) != (expected, env_id):
                wrong.append(f"{env_id} builds {built.family} {built.name}")
        if env_family(env_id) != family or env_family(canonical) != family:
            wrong.append(f"{env_id}: family {env_family(env_id)}, its entry point's {family}")
    assert not wrong, "\n".join(wrong)
    assert families.get("atari", 0) > 100 and families.get("mujoco", 0) > 10, families
    assert families.get("classic_control", 0) >= 5, families


def test_a_gymnasium_id_named_like_a_rom_stays_that_env() -> None:
    """Gymnasium's toy-text ``Blackjack-v1`` is not ale-py's ``blackjack`` ROM."""
    assert canonical_env_id("Blackjack-v1") == "Blackjack-v1"
    assert (resolve_env("Blackjack-v1").family, resolve_env("Blackjack-v1").name) == (
        "gym", "Blackjack-v1")
    assert C.resolve("cartpole-ppo", [], {"env.id": "Blackjack-v1"}).env.id == "Blackjack-v1"
    assert canonical_env_id("Blackjack") == "Blackjack"  # the bare name is the Atari game
    assert resolve_env("Blackjack").name == "blackjack"


@pytest.mark.parametrize("name", ["Seaquest-v5", "ALE/Seaquest-v4", "Seaquest-v1",
                                  "SeaquestNoFrameskip-v5", "Seaquest-ram-v4"])
def test_other_forms_are_no_atari_spelling(name: str) -> None:
    assert atari_rom_id(name) is None and canonical_env_id(name) == name


def test_naming_a_game_imports_no_gymnasium() -> None:
    code = ("import sys; from pome_cli.runs.env_ids import canonical_env_id as c, env_family;"
            "names = [c(n) for n in ('seaquest', 'Seaquest-v4', 'SeaquestNoFrameskip-v4',"
            " 'SeaquestDeterministic-v0', 'ALE/Seaquest-v5', 'Blackjack-v1', 'minatar/breakout')];"
            "families = [env_family(n) for n in ('Pong-v4', 'MinAtar/Breakout-v1')];"
            "print(names, families, 'gymnasium' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=generous(120))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == (
        "['Seaquest', 'Seaquest', 'Seaquest', 'Seaquest', 'Seaquest', 'Blackjack-v1', "
        "'MinAtar/Breakout-v1'] ['atari', 'minatar'] False")
