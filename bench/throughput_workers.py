"""The measurements of ``bench/throughput.py``, each run in a fresh interpreter by it
(``python bench/throughput.py --worker KIND --payload JSON``): the learner's training
iterations, the raw env through the learner's env stack, and Stable-Baselines3's PPO on Atari
and on MuJoCo. Each returns a JSON-able dict (SPS, per-phase seconds, peak memory)."""

from __future__ import annotations

import resource
import statistics
import time
from pathlib import Path
from typing import Any

PHASES = ("time/env_s", "time/policy_s", "time/advantages_s", "time/model_train_s",
          "time/update_s", "time/model_fit_wait_s")
"""Per-iteration phases: env stepping, rollout policy forward, the wrapper's advantage
computation (value passes over real and predicted states, the math), dynamics-model training
(with ``model_fit=background`` on its own thread, beside the update and the next rollout), the
PPO update, and the wait of a rollout's end for the previous rollout's fit (background)."""

def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cuda_peak_mb() -> float | None:
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        return torch.cuda.max_memory_allocated() / 2**20
    return None


def worker_train(preset: str, env: str, iterations: int, warmup: int, device: str,
                 overrides: list[str], roofline: bool = False,
                 peak_size: int = 2048) -> dict[str, Any]:
    """Trains ``warmup + iterations`` iterations of a preset; times the last ``iterations``.

    ``roofline``: afterwards, count each phase's multiply-adds on the last rollout and time
    its kernels alone (``bench/kernel_roofline.py``); the peak RSS is read before that.
    """
    import tempfile

    from pome_cli.learning.learner import PPOTrainer
    from pome_cli.runs import config as config_mod
    from pome_cli.runs.run_logger import RunLogger

    cfg = config_mod.resolve(preset, overrides, {"env.id": env, "device": device})
    if cfg.torch_threads > 0:  # what `pome run` does before it builds its PPOTrainer
        import torch

        torch.set_num_threads(cfg.torch_threads)
    trainer = PPOTrainer(cfg)
    rows: list[dict[str, Any]] = []
    # The last rollout and PPO-update arguments (references, not copies: no cost in the loop).
    last: dict[str, Any] = {}
    wrapper, update = trainer.envs.pome, trainer.ppo_update
    make_rollout = wrapper._rollout  # every model_fit mode builds its rollout here

    def keep_rollout() -> Any:
        last["rollout"] = rollout = make_rollout()
        return rollout

    def keep_update(*args: Any, **kwargs: Any) -> Any:
        last["update"] = (args, kwargs)
        return update(*args, **kwargs)

    if roofline:
        wrapper._rollout, trainer.ppo_update = keep_rollout, keep_update
    with tempfile.TemporaryDirectory() as tmp:
        logger = RunLogger(Path(tmp), config={}, run_name="bench", tensorboard=False)
        trainer.train(Path(tmp), logger, max_iterations=warmup)
        start_step, start = trainer.global_step, time.perf_counter()
        trainer.train(Path(tmp), logger, max_iterations=iterations,
                      on_iteration=rows.append)
        elapsed = time.perf_counter() - start
        steps = trainer.global_step - start_step
        logger.close()
    phases = {p: statistics.median(r[p] for r in rows) for p in PHASES}
    out = {"sps": steps / elapsed, "steps": steps, "seconds": elapsed,
           "wall_s_per_iteration": elapsed / max(1, len(rows)),
           "model_fit": trainer.model_fit,
           "phases": phases, "peak_rss_mb": _peak_rss_mb(), "cuda_peak_mb": _cuda_peak_mb(),
           "threads": __import__("torch").get_num_threads()}
    if roofline and "rollout" in last:
        import kernel_roofline  # bench/kernel_roofline.py, beside this script

        runners = kernel_roofline.phase_runners(trainer, last["rollout"], last["update"])
        seconds = {name: phases[timer] for name, timer in kernel_roofline.TIMER_OF_PHASE.items()}
        out["roofline"] = kernel_roofline.roofline(runners, seconds, peak_size=peak_size)
    trainer.close()
    return out


def worker_raw_env(preset: str, env: str, steps: int, overrides: list[str]) -> dict[str, Any]:
    """Random actions through the learner's env stack (no policy, no wrapper)."""
    import numpy as np

    from pome_cli.envs.factory import make_envs
    from pome_cli.runs import config as config_mod

    cfg = config_mod.resolve(preset, overrides, {"env.id": env})
    envs, _ = make_envs(cfg.env)
    rng = np.random.default_rng(0)
    n = cfg.env.num_envs
    space = envs.single_action_space
    if hasattr(space, "n"):
        actions = rng.integers(0, space.n, size=(steps // n + 10, n))
    else:  # a Box: uniform within its bounds
        actions = rng.uniform(space.low, space.high, size=(steps // n + 10, n, *space.shape))
        actions = actions.astype(space.dtype)
    envs.reset(seed=0)
    for a in actions[:10]:
        envs.step(a)
    start = time.perf_counter()
    for a in actions[10:]:
        envs.step(a)
    elapsed = time.perf_counter() - start
    envs.close()
    done = (len(actions) - 10) * n
    return {"sps": done / elapsed, "steps": done, "seconds": elapsed,
            "peak_rss_mb": _peak_rss_mb()}


def _rollout_stamps() -> Any:
    """An SB3 callback that records the time at each rollout's start (in ``.times``)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Stamps(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.times: list[float] = []

        def _on_rollout_start(self) -> None:
            self.times.append(time.perf_counter())

        def _on_step(self) -> bool:
            return True

    return Stamps()


def worker_sb3(env: str, iterations: int, warmup: int, device: str) -> dict[str, Any]:
    """SB3 PPO with rl-zoo3's Atari hyperparameters; times ``iterations`` rollout+update."""
    try:
        import ale_py
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_atari_env
        from stable_baselines3.common.vec_env import VecFrameStack
    except ImportError as exc:
        return {"skipped": f"stable-baselines3 not installed ({exc.name})"}
    from pome_cli.envs.factory import atari_rom_id

    gym.register_envs(ale_py)
    rom = atari_rom_id(env) or env
    game = "".join(part.capitalize() for part in rom.split("_"))
    vec = VecFrameStack(make_atari_env(f"{game}NoFrameskip-v4", n_envs=8, seed=0), n_stack=4)

    def linear(value: float):
        return lambda progress: progress * value

    model = PPO("CnnPolicy", vec, n_steps=128, batch_size=256, n_epochs=4,
                learning_rate=linear(2.5e-4), clip_range=linear(0.1), ent_coef=0.01,
                vf_coef=0.5, device=device, verbose=0, seed=0)
    stamps = _rollout_stamps()
    total = (warmup + iterations + 1) * 128 * 8
    model.learn(total_timesteps=total, callback=stamps)
    times = stamps.times[warmup:warmup + iterations + 1]
    elapsed = times[-1] - times[0]
    steps = (len(times) - 1) * 1024
    return {"sps": steps / elapsed, "steps": steps, "seconds": elapsed,
            "peak_rss_mb": _peak_rss_mb(), "cuda_peak_mb": _cuda_peak_mb(),
            "threads": __import__("torch").get_num_threads()}


def worker_sb3_mujoco(env: str, iterations: int, warmup: int, device: str,
                      threads: int, num_steps: int = 2048) -> dict[str, Any]:
    """SB3 PPO with the ``mujoco-ppo`` settings; times ``iterations`` rollout+update.

    ``num_steps`` below 2048 (the smoke test) keeps 32 minibatches but runs one epoch.
    """
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize
    except ImportError as exc:
        return {"skipped": f"stable-baselines3 not installed ({exc.name})"}

    if threads > 0:  # what the preset's torch_threads does for ours
        torch.set_num_threads(threads)
    vec = VecNormalize(make_vec_env(env, n_envs=1, seed=0), norm_obs=True, norm_reward=True,
                       clip_obs=10.0, clip_reward=10.0, gamma=0.99)

    model = PPO("MlpPolicy", vec, n_steps=num_steps, batch_size=max(num_steps // 32, 2),
                n_epochs=10 if num_steps == 2048 else 1,
                learning_rate=lambda progress: progress * 3e-4, clip_range=0.2, ent_coef=0.0,
                vf_coef=0.5, max_grad_norm=0.5, gamma=0.99, gae_lambda=0.95, device=device,
                verbose=0, seed=0)
    stamps = _rollout_stamps()
    total = (warmup + iterations + 1) * num_steps
    model.learn(total_timesteps=total, callback=stamps)
    times = stamps.times[warmup:warmup + iterations + 1]
    elapsed = times[-1] - times[0]
    steps = (len(times) - 1) * num_steps
    return {"sps": steps / elapsed, "steps": steps, "seconds": elapsed,
            "peak_rss_mb": _peak_rss_mb(), "cuda_peak_mb": _cuda_peak_mb(),
            "threads": torch.get_num_threads()}


# ------------------------------------------------------------------------------ driver


def measure(kind: str, p: dict[str, Any]) -> dict[str, Any]:
    """Runs the measurement ``kind`` with the payload ``p`` (what ``--worker`` names)."""
    if kind == "train":
        return worker_train(p["preset"], p["env"], p["iterations"], p["warmup"], p["device"],
                            p["overrides"], p.get("roofline", False), p.get("peak_size", 2048))
    if kind == "raw_env":
        return worker_raw_env(p["preset"], p["env"], p["steps"], p["overrides"])
    if kind == "sb3_mujoco":
        return worker_sb3_mujoco(p["env"], p["iterations"], p["warmup"], p["device"],
                                 p["threads"], p["num_steps"])
    return worker_sb3(p["env"], p["iterations"], p["warmup"], p["device"])
