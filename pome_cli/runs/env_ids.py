"""Env names without building an env: the one canonical id of every accepted spelling.

An Atari game's id is the paper's name (``Seaquest``; ``CamelCase`` of the ROM id for a game
outside the paper's tables) for ``seaquest``, ``Seaquest-v4``, ``SeaquestNoFrameskip-v4`` and
``ALE/Seaquest-v5`` alike; a MinAtar name becomes ``MinAtar/<Game>-v<N>``; a Gymnasium id stays
as given. The config stores the canonical id (``env.id`` in ``config.yaml`` and the
checkpoints), so it lives in this layer: naming a game needs neither gymnasium nor torch, nor
:mod:`pome_cli.envs`, which builds the envs.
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
    "MINATAR_GAMES",
    "atari_base",
    "atari_rom_id",
    "canonical_env_id",
    "display_atari",
    "is_minatar",
    "minatar_id",
    "paper_games",
    "rom_ids",
]

MINATAR_GAMES = ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")
"""MinAtar's five games; their ids are ``MinAtar/<Game>-v1`` (minimal action sets)."""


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


def atari_rom_id(name: str) -> str | None:
    """The ROM id of an Atari game name, or ``None``."""
    base = atari_base(name)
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

    Needs neither gymnasium nor torch, and never raises.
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
