"""``pome eval``: play whole games with a checkpoint's policy and report raw scores."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pome_cli.envs.factory import make_envs, resolve_env
from pome_cli.envs.normalization import RolloutNormalization
from pome_cli.learning.agents import ActorCritic, build_agent
from pome_cli.learning.video import EvalVideo, headless_mujoco_gl
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.config import Config
from pome_cli.runs.errors import UserError
from pome_cli.runs.seeds import SeedPlan

__all__ = ["EvalResult", "FinishedGame", "SavedPolicy", "evaluate_checkpoint", "load_policy"]


@dataclass(frozen=True)
class FinishedGame:
    """One game that ``evaluate_checkpoint`` finished, as its ``on_game`` callback gets it."""

    index: int
    """Its place in ``EvalResult.scores`` (and ``eval.json``'s ``scores``), from 0."""
    episodes: int
    """How many games the evaluation plays in all."""
    score: float
    length: int
    elapsed: float
    """Seconds since the first game started (the games run side by side, one per env)."""
    in_video: bool
    """Whether this is the game that the video frames show."""


@dataclass
class EvalResult:
    """Scores (raw game points) and lengths (agent steps) of the evaluated games."""

    env: str
    scores: list[float]
    lengths: list[int]
    global_step: int
    deterministic: bool
    seed: int
    video_game: int | None = None
    """Index in ``scores`` of the game the video frames show; ``None`` without a video."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.scores))

    @property
    def std(self) -> float:
        return float(np.std(self.scores))

    def as_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "episodes": len(self.scores),
            "scores": self.scores,
            "lengths": self.lengths,
            "mean": self.mean,
            "std": self.std,
            "min": float(np.min(self.scores)),
            "max": float(np.max(self.scores)),
            "mean_length": float(np.mean(self.lengths)),
            "global_step": self.global_step,
            "deterministic": self.deterministic,
            "seed": self.seed,
        }


@dataclass
class SavedPolicy:
    """A checkpoint read to play its policy: its contents and its config."""

    path: Path
    state: dict[str, Any]
    """The checkpoint's contents (:func:`pome_cli.runs.checkpoint.load_checkpoint`)."""
    cfg: Config

    def agent(
        self, observation_space: Any, action_space: Any, device: str = "cpu"
    ) -> ActorCritic:
        """The checkpoint's agent for one env's spaces, in eval mode on ``device``;
        :class:`UserError` (one line) where its weights do not fit the spaces' network."""
        family = resolve_env(self.cfg.env.id).family
        agent = build_agent(observation_space, action_space, family=family)
        try:
            agent.load_state_dict(self.state["agent"])
        except (RuntimeError, KeyError) as exc:
            first = str(exc).splitlines()[0]
            raise UserError(
                f"checkpoint {self.path} does not fit its env's network: {first}"
            ) from None
        return agent.to(device).eval()


def load_policy(checkpoint: str | Path) -> SavedPolicy:
    """Reads ``checkpoint`` and its config; :class:`UserError` where the config does not
    load (a checkpoint of an incompatible version)."""
    state = load_checkpoint(checkpoint)
    try:
        cfg = config_mod.from_dict(state["config"])
    except UserError as exc:
        raise UserError(f"checkpoint {checkpoint} has an incompatible config: {exc}") from None
    return SavedPolicy(Path(checkpoint), state, cfg)


def evaluate_checkpoint(
    checkpoint: str | Path,
    *,
    episodes: int = 10,
    seed: int | None = None,
    deterministic: bool = False,
    video_frames: list[np.ndarray] | None = None,
    device: str = "cpu",
    on_game: Callable[[FinishedGame], None] | None = None,
) -> EvalResult:
    """Plays ``episodes`` whole games; appends the first game's frames to ``video_frames``.

    The frames are those of env 0's first game, which need not be the first to finish: its
    index in the scores is ``EvalResult.video_game``. ``on_game`` is called as each game ends.
    """
    if episodes < 1:
        raise UserError("--episodes must be >= 1")
    saved = load_policy(checkpoint)
    num_envs = min(episodes, saved.cfg.env.num_envs)
    envs, spec, screen = _eval_envs(saved, num_envs, video=video_frames is not None)
    try:
        agent = saved.agent(envs.single_observation_space, envs.single_action_space, device)
        seed = SeedPlan(saved.cfg.seed).eval_seed if seed is None else seed
        generator = torch.Generator(device=device)
        generator.manual_seed(seed)
        games = _Games(episodes, num_envs, on_game)
        obs, _ = envs.reset(seed=seed)
        video = None
        if video_frames is not None:
            video = EvalVideo(video_frames, spec, envs, screen)
            video.start(obs, seed)
        while games.playing:
            actions = _policy_actions(agent, obs, generator, deterministic, device,
                                      envs.single_action_space)
            obs, _, _, _, info = envs.step(actions)
            if video is not None:
                video.step(obs, info, actions)
            games.record(info, video)
    finally:
        envs.close()
        if screen is not None:
            screen.close()
    return EvalResult(
        env=spec.display,
        scores=games.scores,
        lengths=games.lengths,
        global_step=int(saved.state["global_step"]),
        deterministic=deterministic,
        seed=seed,
        video_game=games.video_game,
    )


def _eval_envs(saved: SavedPolicy, num_envs: int, *, video: bool) -> tuple[Any, Any, Any]:
    """The evaluation's ``num_envs`` envs (rendering where a Gymnasium env's video needs
    it), their :class:`~pome_cli.envs.factory.EnvSpec`, and for an Atari video the one-env
    copy whose emulator's RGB screen shows the game env 0 plays (it gets env 0's seed and
    actions: ALE is deterministic without sticky actions), else ``None``."""
    cfg = saved.cfg
    env_cfg = dataclasses.replace(cfg.env, num_envs=num_envs)
    if video:
        headless_mujoco_gl(cfg.env.id)
    render = "rgb_array" if video and _needs_render(cfg.env.id) else None
    envs, spec = make_envs(env_cfg, render_mode=render)
    screen = None
    if video and spec.family == "atari":
        screen, _ = make_envs(dataclasses.replace(env_cfg, num_envs=1), atari_screen=True)
    try:
        envs = _normalized(envs, cfg, saved.state, saved.path)
    except BaseException:
        envs.close()
        if screen is not None:
            screen.close()
        raise
    return envs, spec, screen


def _policy_actions(
    agent: ActorCritic, obs: np.ndarray, generator: torch.Generator, deterministic: bool,
    device: str, action_space: Any,
) -> np.ndarray:
    """The policy's actions at ``obs`` (its mode, or sampled from ``generator``), for the
    envs: a Gaussian's within the action bounds."""
    with torch.no_grad():
        params, _ = agent(torch.from_numpy(obs).to(device))
        if deterministic:
            actions = agent.distribution.mode(params)
        else:
            actions, _ = agent.distribution.sample(params, generator)
    actions_np = actions.cpu().numpy()
    if agent.distribution.continuous:
        actions_np = np.clip(actions_np, action_space.low, action_space.high)
    return actions_np


class _Games:
    """The finished games' scores and lengths: ``episodes`` in all, shared out over the
    envs (env ``i`` plays its quota; games beyond it are not counted)."""

    def __init__(self, episodes: int, num_envs: int,
                 on_game: Callable[[FinishedGame], None] | None) -> None:
        self.episodes = episodes
        self.on_game = on_game
        self.quota = np.full(num_envs, episodes // num_envs)
        self.quota[: episodes % num_envs] += 1
        self.done = np.zeros(num_envs, dtype=int)
        self.scores: list[float] = []
        self.lengths: list[int] = []
        self.video_game: int | None = None
        self.started = time.monotonic()

    @property
    def playing(self) -> bool:
        """Whether some env has not played its quota yet."""
        return bool((self.done < self.quota).any())

    def record(self, info: dict[str, Any], video: EvalVideo | None) -> None:
        """Counts the games that ended in a step (``info["_episode"]``); the end of env 0's
        first game ends ``video``'s recording."""
        if "_episode" not in info:
            return
        for i in np.flatnonzero(info["_episode"]):
            in_video = bool(i == 0 and video is not None and video.recording)
            if in_video:
                video.recording = False  # type: ignore[union-attr]
            if self.done[i] >= self.quota[i]:
                continue
            self.done[i] += 1
            if in_video:
                self.video_game = len(self.scores)
            self.scores.append(float(info["episode"]["r"][i]))
            self.lengths.append(int(info["episode"]["l"][i]))
            if self.on_game is not None:
                self.on_game(FinishedGame(
                    index=len(self.scores) - 1, episodes=self.episodes, score=self.scores[-1],
                    length=self.lengths[-1], elapsed=time.monotonic() - self.started,
                    in_video=in_video,
                ))


def _normalized(envs: Any, cfg: Any, state: dict[str, Any], checkpoint: Path) -> Any:
    """The envs under the training run's observation normalisation, its statistics frozen
    (fresh statistics at evaluation would feed the policy other inputs than it learned on)."""
    if not cfg.env.normalize_obs:
        return envs
    saved = state.get("normalization")
    if saved is None:
        raise UserError(
            f"checkpoint {checkpoint} holds no normalisation statistics, but its config "
            "normalises observations"
        )
    normalized = RolloutNormalization(envs, gamma=cfg.ppo.gamma, normalize_obs=True,
                                      normalize_reward=False, obs_clip=cfg.env.obs_clip,
                                      frozen=True)
    normalized.load_state_dict(saved)
    return normalized


def _needs_render(env_id: str) -> bool:
    return resolve_env(env_id).family in ("gym", "minigrid")
