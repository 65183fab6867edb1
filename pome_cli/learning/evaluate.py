"""``pome eval``: play whole games with a checkpoint's policy and report raw scores."""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pome_cli.envs.factory import make_envs
from pome_cli.envs.normalization import RolloutNormalization
from pome_cli.learning.agents import build_agent
from pome_cli.runs import config as config_mod
from pome_cli.runs.checkpoint import load_checkpoint
from pome_cli.runs.errors import UserError
from pome_cli.runs.seeds import SeedPlan

__all__ = ["EvalResult", "FinishedGame", "evaluate_checkpoint", "grid_to_rgb"]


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


def grid_to_rgb(grid: np.ndarray, scale: int = 16) -> np.ndarray:
    """A MinAtar ``(H, W, C)`` boolean grid as an RGB image, one colour per channel."""
    channels = grid.shape[-1]
    rng = np.random.default_rng(0)
    palette = np.concatenate(
        [np.zeros((1, 3)), rng.integers(60, 256, size=(channels, 3))]
    ).astype(np.uint8)
    index = np.where(grid.any(-1), grid.argmax(-1) + 1, 0)
    image = palette[index]
    return image.repeat(scale, 0).repeat(scale, 1)


def _frame(family: str, obs: np.ndarray, envs: Any) -> np.ndarray | None:
    """The video frame of env 0 for MinAtar and Gymnasium envs (Atari records its screen copy)."""
    if family == "minatar":
        return grid_to_rgb(np.asarray(obs[0], dtype=bool))
    try:
        frames = envs.render()
    except Exception:
        return None
    if frames is None:
        return None
    first = frames[0] if isinstance(frames, (tuple, list)) else frames
    return None if first is None else np.asarray(first, dtype=np.uint8)


def _check_renders(envs: Any, env: str) -> None:
    """:class:`UserError` (one line) if a Gymnasium env cannot render its frames."""
    try:
        frames = envs.render()
    except Exception as exc:  # e.g. DependencyNotInstalled: pygame for classic control
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        # A renderer that failed half-built (MuJoCo without its GL library) raises again in
        # its __del__; the process is ending with the line below, so keep that one alone.
        sys.unraisablehook = lambda unraisable: None
        hint = ""
        if "gl" in first.lower() or "mesa" in first.lower():
            hint = ("; MuJoCo renders off screen with MUJOCO_GL=egl (libegl1) or "
                    "MUJOCO_GL=osmesa (libosmesa6)")
        raise UserError(f"--video: {env} cannot render its frames: {first}{hint}") from None
    if frames is None:
        raise UserError(f"--video: {env} does not render frames (no rgb_array render mode)")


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
    state = load_checkpoint(checkpoint)
    try:
        cfg = config_mod.from_dict(state["config"])
    except UserError as exc:
        raise UserError(f"checkpoint {checkpoint} has an incompatible config: {exc}") from None
    num_envs = min(episodes, cfg.env.num_envs)
    env_cfg = dataclasses.replace(cfg.env, num_envs=num_envs)
    render = "rgb_array" if video_frames is not None else None
    if render is not None:
        _headless_mujoco_gl(cfg.env.id)
    envs, spec = make_envs(env_cfg, render_mode=render if _needs_render(cfg.env.id) else None)
    # Atari video: the emulator's RGB screen of the game env 0 plays, from a one-env copy
    # that gets env 0's seed and actions (ALE is deterministic without sticky actions).
    screen = None
    if video_frames is not None and spec.family == "atari":
        screen, _ = make_envs(dataclasses.replace(env_cfg, num_envs=1), atari_screen=True)
    try:
        envs = _normalized(envs, cfg, state, checkpoint)
        agent = build_agent(envs.single_observation_space, envs.single_action_space)
        try:
            agent.load_state_dict(state["agent"])
        except (RuntimeError, KeyError) as exc:
            first = str(exc).splitlines()[0]
            raise UserError(
                f"checkpoint {checkpoint} does not fit its env's network: {first}"
            ) from None
        agent.to(device).eval()
        seed = SeedPlan(cfg.seed).eval_seed if seed is None else seed
        generator = torch.Generator(device=device)
        generator.manual_seed(seed)
        quota = np.full(num_envs, episodes // num_envs)
        quota[: episodes % num_envs] += 1
        done_count = np.zeros(num_envs, dtype=int)
        scores: list[float] = []
        lengths: list[int] = []
        video_game: int | None = None
        started = time.monotonic()
        obs, _ = envs.reset(seed=seed)
        recording = video_frames is not None

        def record(frame: np.ndarray | None) -> None:
            if frame is not None:
                video_frames.append(frame)  # type: ignore[union-attr]

        if recording and spec.family == "gym":
            _check_renders(envs, spec.display)  # before the games, not after them
        if recording:
            record(screen.reset(seed=seed)[0][0, -1] if screen is not None
                   else _frame(spec.family, obs, envs))
        while (done_count < quota).any():
            with torch.no_grad():
                params, _ = agent(torch.from_numpy(obs).to(device))
                if deterministic:
                    actions = agent.distribution.mode(params)
                else:
                    actions, _ = agent.distribution.sample(params, generator)
            actions_np = actions.cpu().numpy()
            if agent.distribution.continuous:  # the env gets the action within its bounds
                space = envs.single_action_space
                actions_np = np.clip(actions_np, space.low, space.high)
            obs, _, _, _, info = envs.step(actions_np)
            if recording and screen is not None:
                screen_obs, *_, screen_info = screen.step(actions_np[:1])
                if "_episode" in screen_info:  # the game's last screen, not the next game's
                    screen_obs = screen_info["final_obs"]
                record(screen_obs[0, -1])
            elif recording:
                shown = obs
                if spec.family == "minatar" and "_final_obs" in info and info["_final_obs"][0]:
                    shown = info["final_obs"][:1]  # the game's last grid, not the next game's
                record(_frame(spec.family, shown, envs))
            if "_episode" in info:
                for i in np.flatnonzero(info["_episode"]):
                    in_video = bool(i == 0 and recording)
                    if in_video:
                        recording = False
                    if done_count[i] < quota[i]:
                        done_count[i] += 1
                        if in_video:
                            video_game = len(scores)
                        scores.append(float(info["episode"]["r"][i]))
                        lengths.append(int(info["episode"]["l"][i]))
                        if on_game is not None:
                            on_game(FinishedGame(
                                index=len(scores) - 1, episodes=episodes, score=scores[-1],
                                length=lengths[-1], elapsed=time.monotonic() - started,
                                in_video=in_video,
                            ))
    finally:
        envs.close()
        if screen is not None:
            screen.close()
    return EvalResult(
        env=spec.display,
        scores=scores,
        lengths=lengths,
        global_step=int(state["global_step"]),
        deterministic=deterministic,
        seed=seed,
        video_game=video_game,
    )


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


def _headless_mujoco_gl(env_id: str) -> None:
    """MuJoCo renders off screen through EGL unless ``MUJOCO_GL`` says otherwise (its default,
    GLFW, needs a display). Set before the env, and so MuJoCo's renderer, is built."""
    from pome_cli.envs.factory import is_mujoco

    if is_mujoco(env_id):
        os.environ.setdefault("MUJOCO_GL", "egl")


def _needs_render(env_id: str) -> bool:
    from pome_cli.envs.factory import resolve_env

    return resolve_env(env_id).family == "gym"


def write_video(path: str | Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """Writes frames as MP4 (imageio-ffmpeg) or GIF (by the file's suffix)."""
    import imageio.v2 as imageio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise UserError(f"--video must end in .mp4 or .gif, got {path.name}")
    if not frames:
        raise UserError("no frames to write: this env does not render")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{suffix}")
    try:
        if suffix == ".gif":
            imageio.mimsave(tmp, frames, duration=1000 / fps, loop=0)
        else:
            # H.264 in yuv420p needs even sides; pad by a row or column only where odd.
            height, width = frames[0].shape[:2]
            pad = [(0, height % 2), (0, width % 2), (0, 0)]
            frames = [np.pad(f, pad) for f in frames]
            imageio.mimsave(tmp, frames, fps=fps, macro_block_size=2)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
