"""Env names without building an env: the one canonical id of every accepted spelling.

An Atari game's id is the paper's name (``Seaquest``; ``CamelCase`` of the ROM id for a game
outside the paper's tables) for ``seaquest``, ``Seaquest-v4``, ``SeaquestNoFrameskip-v4`` and
``ALE/Seaquest-v5`` alike; a MinAtar name becomes ``MinAtar/<Game>-v<N>``; a Gymnasium id stays
as given. The config stores the canonical id (``env.id`` in ``config.yaml`` and the
checkpoints), so it lives in this layer: naming a game needs neither gymnasium nor torch, nor
:mod:`pome_cli.envs`, which builds the envs.

Only the Atari spellings name a game (:data:`ATARI_SPELLINGS`): a bare name (``seaquest``),
``<Game>-v0``/``-v4``, ``<Game>NoFrameskip-v0``/``-v4``, ``<Game>Deterministic-v0``/``-v4``
and ``ALE/<Game>-v5``, the forms ale-py and gym registered. Any other id keeps its meaning,
so an id that Gymnasium registers for another env (``Blackjack-v1``, its toy-text card game)
is never read as an Atari game of a similar name (``tests/runs/test_env_registry.py`` walks
Gymnasium's whole registry to hold this).

A MiniGrid id (``MiniGrid-DoorKey-5x5-v0``, :func:`is_minigrid`) is a Gymnasium id that
minigrid registers when it is imported; it stays as given.

An env's family (:func:`env_family`: ``atari``, ``minatar``, ``minigrid``, ``mujoco``,
``classic_control``) is what a preset's family is checked against; only a Gymnasium id's
needs gymnasium, imported when it is asked.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import re
from functools import cache
from importlib import resources
from pathlib import Path

__all__ = [
    "ATARI_SPELLINGS",
    "ENV_FAMILIES",
    "MINATAR_GAMES",
    "atari_base",
    "atari_game",
    "atari_rom_id",
    "canonical_env_id",
    "display_atari",
    "entry_point_family",
    "env_family",
    "is_minatar",
    "is_minigrid",
    "minatar_id",
    "paper_games",
    "rom_ids",
]

MINATAR_GAMES = ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")
"""MinAtar's five games; their ids are ``MinAtar/<Game>-v1`` (minimal action sets)."""

ATARI_SPELLINGS = (
    re.compile(r"ALE/(?P<game>[A-Za-z0-9_]+)-v5"),
    re.compile(r"(?P<game>[A-Za-z0-9_]+?)(?:NoFrameskip|Deterministic)?-v[04]"),
    re.compile(r"(?P<game>[A-Za-z0-9_]+)"),
)
"""The whole-id forms that name an Atari game, its name in group ``game``: ``ALE/<Game>-v5``,
``<Game>[NoFrameskip|Deterministic]-v0``/``-v4``, a bare ``<Game>``."""

ENV_FAMILIES: dict[str, tuple[str, str]] = {
    "atari": ("an Atari game", "Atari games"),
    "minatar": ("a MinAtar game", "MinAtar games"),
    "minigrid": ("a MiniGrid env", "MiniGrid envs"),
    "mujoco": ("a MuJoCo env", "MuJoCo envs"),
    "classic_control": ("a classic-control env", "classic-control envs"),
}
"""The env families the presets are made for: one env of it, and its envs, in words."""


@cache
def paper_games() -> tuple[str, ...]:
    """The 49 Atari games of the paper's tables, in the tables' order and spelling."""
    text = resources.files("pome_cli").joinpath("paper_data/table1_ppo_vs_pome_decay.csv")
    with text.open() as f:
        return tuple(row["game"] for row in csv.DictReader(f))


@cache
def rom_ids() -> frozenset[str]:
    """ale-py's ROM ids, read from the list it ships (``roms/md5.json``) without importing it
    (importing ale-py imports gymnasium: naming a game in a config need not), else from
    ``ale_py.roms``."""
    spec = importlib.util.find_spec("ale_py")
    for location in (spec.submodule_search_locations or []) if spec is not None else []:
        listing = Path(location) / "roms" / "md5.json"
        try:
            names = json.loads(listing.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(names, dict) and names:
            return frozenset(key.split(".")[0] for key in names)
    from ale_py import roms

    return frozenset(roms.get_allrom_ids())


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def atari_base(name: str) -> str:
    """``name`` without Gymnasium's Atari decorations: ``ALE/``, ``NoFrameskip``,
    ``Deterministic``, ``-vN`` (``ALE/Seaquest-v5`` → ``Seaquest``)."""
    base = name
    if base.startswith("ALE/"):
        base = base[4:]
    base = re.sub(r"(NoFrameskip)?-v\d+$", "", base)
    return re.sub(r"Deterministic$", "", base)


def atari_game(name: str) -> str | None:
    """The game part of an Atari spelling (:data:`ATARI_SPELLINGS`: ``SeaquestNoFrameskip-v4``
    → ``Seaquest``), or ``None`` when ``name`` is in none of those forms."""
    for spelling in ATARI_SPELLINGS:
        match = spelling.fullmatch(name)
        if match is not None:
            return match["game"]
    return None


def atari_rom_id(name: str) -> str | None:
    """The ROM id of an Atari game named in one of :data:`ATARI_SPELLINGS` (any case, CamelCase
    or the ROM's snake_case), or ``None``: an id in another form is no Atari game."""
    base = atari_game(name)
    if base is None:
        return None
    ids = rom_ids()
    for candidate in (base, _snake(base), base.lower()):
        if candidate in ids:
            return candidate
    squashed = {rom.replace("_", ""): rom for rom in ids}
    return squashed.get(base.lower().replace("_", ""))


def display_atari(rom: str) -> str:
    for game in paper_games():
        if _snake(game) == rom:
            return game
    return "".join(part.capitalize() for part in rom.split("_"))


def is_minatar(name: str) -> bool:
    return name.lower().startswith("minatar/")


MINIGRID_PREFIX = "MiniGrid-"
"""How minigrid's own ids begin (``MiniGrid-DoorKey-5x5-v0``); its ``BabyAI-*`` ids are of the
family by their entry point (:func:`entry_point_family`) once minigrid is imported."""


def is_minigrid(name: str) -> bool:
    """Whether ``name`` is spelt as a MiniGrid id (``MiniGrid-...``), registered or not."""
    return name.startswith(MINIGRID_PREFIX)


def display_minatar(minatar: str) -> str:
    """The folder name of a MinAtar id (``MinAtar-Breakout`` for ``MinAtar/Breakout-v1``), as
    a sweep's run directories and reports name the game."""
    return "MinAtar-" + minatar.split("/")[1].split("-")[0]


def minatar_id(name: str) -> str | None:
    """``MinAtar/<Game>-v<N>`` of a MinAtar name (any case; no version: ``v1``), or ``None``."""
    if not is_minatar(name):
        return None
    game = name.split("/", 1)[1].lower()
    for known in MINATAR_GAMES:
        for version in ("v0", "v1"):
            if game in (known.lower(), f"{known}-{version}".lower()):
                suffix = version if game.endswith(version) else "v1"
                return f"MinAtar/{known}-{suffix}"
    return None


def canonical_env_id(name: str) -> str:
    """The one id of an env name, what configs store: an Atari game's paper name
    (``Seaquest`` for ``seaquest``, ``Seaquest-v4``, ``SeaquestNoFrameskip-v4``,
    ``ALE/Seaquest-v5``), ``MinAtar/<Game>-v<N>`` for a MinAtar name, anything else as given
    (Gymnasium ids, and names no family knows: :func:`resolve_env` refuses those).

    Only :data:`ATARI_SPELLINGS` are read as Atari games, so an id Gymnasium registers for
    another env stays that env (``Blackjack-v1``). Needs neither gymnasium nor torch, and
    never raises.
    """
    if name in paper_games():
        return name
    minatar = minatar_id(name)
    if minatar is not None:
        return minatar
    if is_minatar(name):
        return name
    rom = atari_rom_id(name)
    return display_atari(rom) if rom is not None else name


def entry_point_family(entry_point: object) -> str | None:
    """The family of a Gymnasium registry entry by its ``entry_point`` (``module:Class``, or a
    callable): ale-py's → ``atari``, MinAtar's → ``minatar``, minigrid's → ``minigrid``,
    MuJoCo's (Gymnasium's ``envs.mujoco`` and the stub of its mujoco-py versions) →
    ``mujoco``, Gymnasium's ``envs.classic_control`` → ``classic_control``; any other →
    ``None``."""
    if isinstance(entry_point, str):
        where = entry_point
    else:
        module = getattr(entry_point, "__module__", "") or ""
        where = f"{module}:{getattr(entry_point, '__qualname__', '')}"
    package = re.split(r"[.:]", where, maxsplit=1)[0]
    if package == "ale_py":
        return "atari"
    if package == "minatar":
        return "minatar"
    if package == "minigrid":
        return "minigrid"
    if "mujoco" in where:
        return "mujoco"
    if where.startswith("gymnasium.envs.classic_control"):
        return "classic_control"
    return None


def env_family(name: str) -> str | None:
    """The family of an env name (a key of :data:`ENV_FAMILIES`), or ``None`` for an env of
    none of them (Box2D, toy text, an env registered by a user) and for an unknown name.

    A MinAtar name, a MiniGrid id and an Atari spelling need no gymnasium; any other name is
    looked up in Gymnasium's registry (:func:`entry_point_family`), gymnasium imported here.
    """
    if is_minatar(name):
        return "minatar"
    if is_minigrid(name):
        return "minigrid"
    if name in paper_games() or atari_rom_id(name) is not None:
        return "atari"
    import gymnasium as gym

    spec = gym.registry.get(name)
    return entry_point_family(spec.entry_point) if spec is not None else None
