"""Environment names and construction: Atari (ale-py), MinAtar, and any Gymnasium id.

* Atari games go through ale-py's native ``AtariVectorEnv`` with the NoFrameskip-v4 / ppo2
  protocol: no sticky actions, 4 frames per step max-pooled, 84×84 grayscale, 4 stacked
  frames, up to 30 no-op starts, FIRE on reset, NoFrameskip-v4's episode cap (400,000 frames,
  300,000 for SpaceInvaders, as a truncation); then
  :class:`~pome_cli.envs.env_wrappers.AtariLearningSignals` for life-loss terminals, FIRE after a
  lost life (``env.fire_on_life_loss``), clipped rewards and raw whole-game scores. Paper
  names (``Seaquest``, ``MontezumaRevenge``), ROM ids (``seaquest``) and Gymnasium ids
  (``ALE/Seaquest-v5``, ``SeaquestNoFrameskip-v4``, ``Seaquest-v4``) all work; the settings
  are ours, not those of the registered id, so they are one game, stored under one id. Only
  those Atari spellings name a game: a Gymnasium id of another env is that env
  (``Blackjack-v1`` is Gymnasium's card game, not the ``blackjack`` ROM).
* MinAtar ids (``MinAtar/Breakout-v1``) need the ``minatar`` extra.
* MiniGrid ids (``MiniGrid-DoorKey-5x5-v0``, and minigrid's ``BabyAI-*`` ids) need the
  ``minigrid`` extra: each sub-env is wrapped in minigrid's ``ImgObsWrapper`` (the 7×7×3
  egocentric view of object, colour and state indices, uint8) before ``gymnasium.make_vec``
  vectorises them with SAME_STEP autoreset; a time-out (``max_steps``) is a truncation, and
  each finished episode's success (it terminated with a positive reward) is in its
  statistics.
* Any other Gymnasium id goes through ``gymnasium.make_vec`` with SAME_STEP autoreset.

Every accepted spelling of a game has one canonical id (:func:`canonical_env_id`): the paper's
name for an Atari game (``Seaquest``; ``CamelCase`` of the ROM id for a game outside the
paper's tables), ``MinAtar/<Game>-v<N>`` for MinAtar, a Gymnasium id as given. The config
stores it (``env.id`` in ``config.yaml`` and the checkpoints) and "did you mean"
suggestions are in that form, one per game. Naming a game needs neither gymnasium nor torch
(the config resolves ids with it); building one does.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pome_cli.runs.env_ids import (
    MINATAR_GAMES,
    atari_base,
    atari_rom_id,
    canonical_env_id,
    display_atari,
    display_minatar,
    entry_point_family,
    is_minatar,
    is_minigrid,
    minatar_id,
    paper_games,
    rom_ids,
)
from pome_cli.runs.errors import UserError
from pome_cli.runs.suggest import did_you_mean

if TYPE_CHECKING:
    from gymnasium.vector import VectorEnv

    from pome_cli.runs.config import EnvConfig

__all__ = [
    "GYM_EXAMPLES",
    "MINATAR_GAMES",
    "MINIGRID_EXAMPLES",
    "MINIGRID_INSTALL",
    "EnvSpec",
    "canonical_env_id",
    "make_envs",
    "paper_games",
    "resolve_env",
]

GYM_EXAMPLES = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0")
"""Gymnasium ids that ``pome envs`` lists as examples (any Discrete-action Box-obs id works)."""

MINIGRID_EXAMPLES = (
    "MiniGrid-DoorKey-5x5-v0",
    "MiniGrid-DoorKey-8x8-v0",
    "MiniGrid-KeyCorridorS3R1-v0",
    "MiniGrid-FourRooms-v0",
    "MiniGrid-MultiRoom-N4-S5-v0",
)
"""MiniGrid ids that ``pome envs`` lists as examples (every ``MiniGrid-*`` id works)."""

MINIGRID_INSTALL = 'pip install -e ".[minigrid]"'
"""How to install the MiniGrid family (in the pome checkout)."""


@dataclass(frozen=True)
class EnvSpec:
    """A resolved environment name."""

    family: str
    """'atari', 'minatar', 'minigrid' or 'gym'."""
    name: str
    """The ROM id (atari) or the Gymnasium id."""
    display: str
    """A short name for run directories and tables."""

    @property
    def id(self) -> str:
        """The canonical id: what ``env.id`` stores (the paper's name of an Atari game)."""
        return self.display if self.family == "atari" else self.name


def _ensure_minatar() -> None:
    import gymnasium as gym

    try:
        import minatar.gym as minatar_gym
    except ImportError:
        raise UserError(
            "MinAtar is not installed: pip install -e \".[minatar]\" (in the pome checkout)"
        ) from None
    if "MinAtar/Breakout-v1" not in gym.registry:
        minatar_gym.register_envs()


def _ensure_minigrid(name: str) -> None:
    """Imports minigrid, which registers its envs; :class:`UserError` naming the extra where it
    is not installed."""
    try:
        import minigrid  # noqa: F401  (importing it registers the MiniGrid-* ids)
    except ImportError:
        raise UserError(f"{name} needs MiniGrid, which is not installed: {MINIGRID_INSTALL} "
                        "(in the pome checkout)") from None


def _minigrid_ids(registered: list[str]) -> list[str]:
    return [k for k in registered if is_minigrid(k)]


def _is_minigrid_entry(name: str) -> bool:
    """Whether a registered id is one of minigrid's (its ``BabyAI-*`` ids too)."""
    import gymnasium as gym

    spec = gym.registry.get(name)
    return spec is not None and entry_point_family(spec.entry_point) == "minigrid"


def resolve_env(name: str) -> EnvSpec:
    """Which family an env name belongs to; :class:`UserError` with suggestions if none."""
    import gymnasium as gym

    if is_minatar(name):
        minatar = minatar_id(name)
        if minatar is not None:
            _ensure_minatar()
            return EnvSpec("minatar", minatar, display_minatar(minatar))
        choices = [f"MinAtar/{g}-v1" for g in MINATAR_GAMES]
        raise UserError(f"unknown MinAtar game '{name}'{_suggest(name, choices)}")
    if is_minigrid(name):
        _ensure_minigrid(name)
        if name in gym.registry:
            return EnvSpec("minigrid", name, name)
        choices = _minigrid_ids(list(gym.registry))
        raise UserError(f"unknown MiniGrid env '{name}'{_suggest(name, choices)}; "
                        "see 'pome envs' for examples")
    rom = atari_rom_id(name)
    if rom is not None:
        return EnvSpec("atari", rom, display_atari(rom))
    if name in gym.registry:
        if _is_minigrid_entry(name):
            return EnvSpec("minigrid", name, name.replace("/", "-"))
        return EnvSpec("gym", name, name.replace("/", "-"))
    _import_minigrid_quietly()
    raise UserError(
        f"unknown environment '{name}'{_suggest(name, _known_ids(list(gym.registry)))}; "
        "see 'pome envs' for the supported names"
    )


def _import_minigrid_quietly() -> None:
    """Registers minigrid's ids where it is installed, so that "did you mean" knows them."""
    with contextlib.suppress(ImportError):
        import minigrid  # noqa: F401


def _known_ids(registered: list[str]) -> list[str]:
    """Every canonical id, one per game: the Atari games (the paper's first), MinAtar's,
    then the registered Gymnasium ids that are neither (ale-py registers ``Seaquest-v4``,
    ``SeaquestNoFrameskip-v4``, ``ALE/Seaquest-v5``, ...: spellings of ``Seaquest``)."""
    atari = list(paper_games())
    atari += sorted({display_atari(rom) for rom in rom_ids()} - set(atari))
    minatar = [f"MinAtar/{g}-v1" for g in MINATAR_GAMES]
    gym_ids = [k for k in registered if not is_minatar(k) and atari_rom_id(k) is None]
    return atari + minatar + gym_ids


def _suggest(name: str, choices: list[str]) -> str:
    """:func:`did_you_mean` over canonical ids, on the name as given, else on it without
    Atari's decorations (``SeaquetsNoFrameskip-v4`` → ``Seaquest``)."""
    return did_you_mean(name, choices) or did_you_mean(atari_base(name), choices)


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


def cpu_cores() -> int:
    """The CPU cores this process may use (:func:`pome_cli.runs.runtime.cpu_cores`)."""
    from pome_cli.runs.runtime import cpu_cores as cores

    return cores()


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
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    from pome_cli.envs.env_wrappers import AtariLearningSignals, EpisodeStatistics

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
    sub_env_wrappers = None
    if spec.family == "minigrid":
        from minigrid.wrappers import ImgObsWrapper

        sub_env_wrappers = [ImgObsWrapper]
    if is_mujoco(spec.name):
        _mujoco_log_to_console_only()
    try:
        base = gym.make_vec(
            spec.name,
            num_envs=env_cfg.num_envs,
            vectorization_mode=env_cfg.vectorization,
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            wrappers=sub_env_wrappers,
            **kwargs,
        )
    except (gym.error.DependencyNotInstalled, ImportError) as exc:
        raise UserError(_missing_dependency(spec.name, exc)) from None
    return EpisodeStatistics(base, record_success=spec.family == "minigrid"), spec


def is_mujoco(env_id: str) -> bool:
    """Whether a registered Gymnasium id is one of its MuJoCo envs (by its entry point:
    :func:`~pome_cli.runs.env_ids.entry_point_family`)."""
    import gymnasium as gym

    spec = gym.registry.get(env_id)
    return spec is not None and entry_point_family(spec.entry_point) == "mujoco"


def _mujoco_log_to_console_only() -> None:
    """MuJoCo's warnings (the v4 models' deprecated ``settotalmass`` among them) go to the
    console only, not also to a ``MUJOCO_LOG.TXT`` in the working directory."""
    try:
        import mujoco
    except ImportError:  # the env's own make says what is missing
        return
    log_config = getattr(mujoco, "MjLogConfig", None)  # MuJoCo 4.1 and later
    if log_config is None:
        return
    log = log_config.get()
    if log.logto_file:
        log.logto_file = False
        log.set()


def _missing_dependency(env_id: str, exc: Exception) -> str:
    """One line for a Gymnasium env whose simulator or package is not installed
    (``DependencyNotInstalled``), or that imports what it needs and fails (``ImportError``: the
    mujoco-py stubs of the v2/v3 MuJoCo ids, an env that needs JAX)."""
    import gymnasium as gym

    if is_mujoco(env_id) and isinstance(exc, gym.error.DependencyNotInstalled):
        return (f"{env_id} needs MuJoCo: pip install -e \".[mujoco]\" (in the pome checkout), "
                "which installs Gymnasium's MuJoCo envs and the simulator")
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"{env_id} cannot be built: {first}"
