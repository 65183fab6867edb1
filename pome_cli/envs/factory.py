"""Environment names and construction: Atari (ale-py), MinAtar, and any Gymnasium id.

* Atari games go through ale-py's native ``AtariVectorEnv`` with the NoFrameskip-v4 / ppo2
  protocol: no sticky actions, 4 frames per step max-pooled, 84×84 grayscale, 4 stacked
  frames, up to 30 no-op starts, FIRE on reset, NoFrameskip-v4's episode cap (400,000 frames,
  300,000 for SpaceInvaders, as a truncation); then
  :class:`~pome_cli.envs.env_wrappers.AtariLearningSignals` for life-loss terminals, FIRE after a
  lost life (``env.fire_on_life_loss``), clipped rewards and raw whole-game scores. Paper
  names (``Seaquest``, ``MontezumaRevenge``), ROM ids (``seaquest``) and Gymnasium ids
  (``ALE/Seaquest-v5``, ``SeaquestNoFrameskip-v4``) all work; the settings are ours, not
  those of the registered id.
* MinAtar ids (``MinAtar/Breakout-v1``) need the ``minatar`` extra.
* Any other Gymnasium id goes through ``gymnasium.make_vec`` with SAME_STEP autoreset.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from functools import cache
from importlib import resources

import gymnasium as gym
from gymnasium.vector import AutoresetMode, VectorEnv

from pome_cli.envs.env_wrappers import AtariLearningSignals, EpisodeStatistics
from pome_cli.runs.config import EnvConfig
from pome_cli.runs.errors import UserError
from pome_cli.runs.runtime import cpu_cores
from pome_cli.runs.suggest import did_you_mean

__all__ = [
    "GYM_EXAMPLES",
    "MINATAR_GAMES",
    "EnvSpec",
    "make_envs",
    "paper_games",
    "resolve_env",
]

GYM_EXAMPLES = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0")
"""Gymnasium ids that ``pome envs`` lists as examples (any Discrete-action Box-obs id works)."""

MINATAR_GAMES = ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")
"""MinAtar's five games; their ids are ``MinAtar/<Game>-v1`` (minimal action sets)."""


@dataclass(frozen=True)
class EnvSpec:
    """A resolved environment name."""

    family: str
    """'atari', 'minatar' or 'gym'."""
    name: str
    """The ROM id (atari) or the Gymnasium id."""
    display: str
    """A short name for run directories and tables."""


@cache
def paper_games() -> tuple[str, ...]:
    """The 49 Atari games of the paper's tables, in the tables' order and spelling."""
    text = resources.files("pome_cli").joinpath("paper_data/table1_ppo_vs_pome_decay.csv")
    with text.open() as f:
        return tuple(row["game"] for row in csv.DictReader(f))


@cache
def _rom_ids() -> frozenset[str]:
    from ale_py import roms

    return frozenset(roms.get_all_rom_ids())


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def atari_rom_id(name: str) -> str | None:
    """The ROM id of an Atari game name, or ``None``."""
    base = name
    if base.startswith("ALE/"):
        base = base[4:]
    base = re.sub(r"(NoFrameskip)?-v\d+$", "", base)
    base = re.sub(r"Deterministic$", "", base)
    ids = _rom_ids()
    for candidate in (base, _snake(base), base.lower()):
        if candidate in ids:
            return candidate
    squashed = {rom.replace("_", ""): rom for rom in ids}
    return squashed.get(base.lower().replace("_", ""))


def _display_atari(rom: str) -> str:
    for game in paper_games():
        if _snake(game) == rom:
            return game
    return "".join(part.capitalize() for part in rom.split("_"))


def _ensure_minatar() -> None:
    try:
        import minatar.gym as minatar_gym
    except ImportError:
        raise UserError(
            "MinAtar is not installed: pip install \"pome-rl[minatar]\""
        ) from None
    if "MinAtar/Breakout-v1" not in gym.registry:
        minatar_gym.register_envs()


def resolve_env(name: str) -> EnvSpec:
    """Which family an env name belongs to; :class:`UserError` with suggestions if none."""
    if name.startswith("MinAtar/") or name.lower().startswith("minatar/"):
        game = name.split("/", 1)[1]
        for known in MINATAR_GAMES:
            for version in ("v0", "v1"):
                if game.lower() in (known.lower(), f"{known}-{version}".lower()):
                    _ensure_minatar()
                    suffix = version if game.lower().endswith(version) else "v1"
                    return EnvSpec("minatar", f"MinAtar/{known}-{suffix}", f"MinAtar-{known}")
        choices = [f"MinAtar/{g}-v1" for g in MINATAR_GAMES]
        raise UserError(f"unknown MinAtar game '{name}'{did_you_mean(name, choices)}")
    rom = atari_rom_id(name)
    if rom is not None:
        return EnvSpec("atari", rom, _display_atari(rom))
    if name in gym.registry:
        return EnvSpec("gym", name, name.replace("/", "-"))
    choices = list(paper_games()) + sorted(_rom_ids()) + [
        f"MinAtar/{g}-v1" for g in MINATAR_GAMES
    ] + [k for k in gym.registry if not k.startswith("ALE/")]
    raise UserError(
        f"unknown environment '{name}'{did_you_mean(name, choices)}; "
        "see 'pome envs' for the supported names"
    )


NOFRAMESKIP_V4_FRAME_CAP = 400_000
"""Emulator frames per episode of gym's ``<Game>NoFrameskip-v4`` (``4 × 100,000``)."""

NOFRAMESKIP_V4_FRAME_CAPS = {"space_invaders": 300_000}
"""Games whose NoFrameskip-v4 cap differs (gym registered them with a frame skip of 3)."""


def episode_frame_cap(rom: str, configured: int | None) -> int:
    """The frame cap of a game: ``configured``, or NoFrameskip-v4's when it is ``None``."""
    if configured is not None:
        return int(configured)
    return NOFRAMESKIP_V4_FRAME_CAPS.get(rom, NOFRAMESKIP_V4_FRAME_CAP)


ATARI_SCREEN = (210, 160)
"""The emulator's screen, height × width."""


def atari_threads(env_cfg: EnvConfig) -> int:
    """The emulator threads of an Atari vector env: ``env.num_threads``, or with 0 one per
    CPU core this process may use (:func:`~pome_cli.runs.runtime.cpu_cores`), at most one
    per env (a thread steps whole envs: more threads than envs would idle)."""
    if env_cfg.num_threads > 0:
        return env_cfg.num_threads
    return min(cpu_cores(), env_cfg.num_envs)


def make_envs(
    env_cfg: EnvConfig, *, render_mode: str | None = None, atari_screen: bool = False
) -> tuple[VectorEnv, EnvSpec]:
    """The learner's vector env (SAME_STEP autoreset, episode statistics in info).

    ``atari_screen``: Atari only, observations are the emulator's RGB screen
    ``(1, 210, 160, 3)`` (one frame, not max-pooled) instead of the learner's 84×84 stack;
    the game, its seeding, no-ops, FIRE and life handling are the same, so a copy stepped
    with the same actions and seed plays the same game (``pome eval --video``).
    """
    spec = resolve_env(env_cfg.id)
    if spec.family == "atari":
        from ale_py.vector_env import AtariVectorEnv

        threads = atari_threads(env_cfg)
        height, width = ATARI_SCREEN if atari_screen else (84, 84)
        base = AtariVectorEnv(
            spec.name,
            env_cfg.num_envs,
            num_threads=threads,
            autoreset_mode=AutoresetMode.SAME_STEP,
            max_num_frames_per_episode=episode_frame_cap(spec.name, env_cfg.max_episode_frames),
            repeat_action_probability=env_cfg.repeat_action_probability,
            frameskip=env_cfg.frame_skip,
            stack_num=1 if atari_screen else env_cfg.frame_stack,
            img_height=height,
            img_width=width,
            grayscale=not atari_screen,
            maxpool=not atari_screen,
            noop_max=env_cfg.noop_max,
            episodic_life=False,
            life_loss_info=False,
            reward_clipping=False,
            use_fire_reset=True,
        )
        envs: VectorEnv = AtariLearningSignals(
            base,
            life_loss_terminal=env_cfg.life_loss_terminal,
            clip_rewards=env_cfg.clip_rewards,
            fire_on_life_loss=env_cfg.fire_on_life_loss,
            action_set=list(base.ale.get_action_set()),
        )
        return envs, spec
    kwargs = {}
    if env_cfg.max_episode_steps is not None:
        kwargs["max_episode_steps"] = env_cfg.max_episode_steps
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    base = gym.make_vec(
        spec.name,
        num_envs=env_cfg.num_envs,
        vectorization_mode=env_cfg.vectorization,
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
        **kwargs,
    )
    return EpisodeStatistics(base), spec
