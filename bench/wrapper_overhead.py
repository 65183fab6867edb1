"""How much time PomeVectorWrapper adds per rollout, on CPU.

Fake vector envs return pre-generated random observations, so the env's own cost is left
out; the learner side is simulated by a value network that is evaluated once per step and
handed over with ``provide_values`` (as ``examples/ppo_with_pome.py`` does). The wrapper
itself is not modified: timing shims are put on the instance in place of ``_finish_rollout``
(the end-of-rollout work), ``_train_model`` (the dynamics model's update) and ``value_fn``
(every value pass), and on ``pome_core._model_evaluation`` (the model's forward pass over
the rollout, the values of its predicted states and their comparison with the true ones,
restored after each setting), and the phases are

* ``advantages``: ``_finish_rollout`` minus ``_train_model``: the value passes (V(s_k), the
  values of the predicted states T̂(s_t, a_t) and of truncated final observations, plus every
  V(s_t) the learner did not provide), the model's forward pass and the math;
* ``· value passes`` / ``· model forward``: those parts of it (``model forward`` is
  ``_model_evaluation`` less the value passes made inside it, which count as value passes);
* ``model training``: ``_train_model`` (``model_epochs`` passes of ``model_minibatches``
  Adam steps over the rollout).

Shapes: Atari (8 envs × 128 steps, uint8 (4, 84, 84) frames, Discrete(18), Nature-CNN
critic), for both ``frame_prediction="newest"`` and ``"all"``; CartPole (4 envs × 128 steps,
float32 (4,), Discrete(2), 64-64 tanh MLP critic). ``model_free`` rows are the wrapper with
no model (plain GAE), for reference.

    python bench/wrapper_overhead.py --repeats 5 --threads 2 --json /tmp/overhead.json

The default run (5 timed rollouts after 1 warm-up per setting) takes about 75 s on an idle
2-core Xeon (longer when the cores are shared), nearly all of it in the Atari model training;
``--only cartpole`` takes seconds.
The numbers are wall times: other load on the machine shows up in them (compare min and max).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from machine import machine_info  # bench/machine.py, beside this script
from torch import nn

from wrappers import PomeVectorWrapper, pome_core


class FakeVectorEnv(VectorEnv):
    """A ``SAME_STEP`` vector env that returns random observations from a pre-made pool.

    Each env ends an episode with probability ``done_prob`` per step (half terminated, half
    truncated), with ``info["final_obs"]`` as a dense array and its ``_final_obs`` mask, the
    way ale-py's ``AtariVectorEnv`` reports them.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(
        self,
        num_envs: int,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Discrete,
        *,
        done_prob: float,
        reward_prob: float,
        pool_size: int = 32,
        seed: int = 0,
    ) -> None:
        self.num_envs = num_envs
        self.single_observation_space = observation_space
        self.single_action_space = action_space
        self.observation_space = batch_space(observation_space, num_envs)
        self.action_space = batch_space(action_space, num_envs)
        self.done_prob = done_prob
        self.reward_prob = reward_prob
        self._rng = np.random.default_rng(seed)
        shape = (pool_size, num_envs, *observation_space.shape)
        if observation_space.dtype == np.uint8:
            self._pool = self._rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            self._pool = self._rng.standard_normal(shape).astype(observation_space.dtype)
        self._i = 0

    def _next_obs(self) -> np.ndarray:
        self._i = (self._i + 1) % len(self._pool)
        return self._pool[self._i]

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, int):
            self._rng = np.random.default_rng(seed)
        return self._next_obs(), {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n = self.num_envs
        rewards = (self._rng.random(n) < self.reward_prob).astype(np.float32)
        dones = self._rng.random(n) < self.done_prob
        split = self._rng.random(n) < 0.5
        terminated, truncated = dones & split, dones & ~split
        info: dict[str, Any] = {}
        if dones.any():
            info["final_obs"] = self._next_obs().copy()
            info["_final_obs"] = dones.copy()
        return self._next_obs(), rewards, terminated, truncated, info


def nature_cnn_critic(obs_shape: tuple[int, ...]) -> nn.Module:
    """The Nature-DQN torso (conv 32 8×8/4, 64 4×4/2, 64 3×3/1, linear 512) and a value head."""
    channels = obs_shape[0]
    return nn.Sequential(
        nn.Conv2d(channels, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * 7 * 7, 512),
        nn.ReLU(),
        nn.Linear(512, 1),
    )


def mlp_critic(obs_dim: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1)
    )


@dataclass
class Setting:
    """One benchmarked configuration: a fake env, a critic and the wrapper's options."""

    shape: str
    num_envs: int
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Discrete
    critic: Callable[[], nn.Module]
    obs_scale: float
    done_prob: float
    reward_prob: float
    target: str = "pome"
    frame_prediction: str = "newest"
    model_epochs: int = 4
    provide_values: bool = True
    with_training: bool = True
    """whether this setting's rows include the model-training phase"""


def atari(frame_prediction: str, **kwargs: Any) -> Setting:
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    shape = "Atari 8x128, u8 (4,84,84), Discrete(18)"
    if kwargs.get("target", "pome") != "model_free":
        shape += f", frame={frame_prediction}"
    return Setting(
        shape=shape,
        num_envs=8,
        observation_space=space,
        action_space=gym.spaces.Discrete(18),
        critic=lambda: nature_cnn_critic(space.shape),
        obs_scale=255.0,
        done_prob=0.002,
        reward_prob=0.05,
        frame_prediction=frame_prediction,
        **kwargs,
    )


def cartpole(**kwargs: Any) -> Setting:
    space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    return Setting(
        shape="CartPole 4x128, f32 (4,), Discrete(2)",
        num_envs=4,
        observation_space=space,
        action_space=gym.spaces.Discrete(2),
        critic=lambda: mlp_critic(4),
        obs_scale=1.0,
        done_prob=0.02,
        reward_prob=1.0,
        **kwargs,
    )


def settings() -> list[Setting]:
    """The configurations. Those that only add advantage rows freeze the model
    (``model_epochs=0``) to save time: training does not change the cost of the forward
    passes. Not providing V(s_t) adds the same value pass whatever the frame model, so that
    variant is run for ``frame="newest"`` only."""
    no_train = {"model_epochs": 0, "with_training": False}
    return [
        atari("newest"),
        atari("newest", provide_values=False, **no_train),
        atari("all"),
        atari("newest", target="model_free", with_training=False),
        cartpole(),
        cartpole(provide_values=False, **no_train),
        cartpole(target="model_free", with_training=False),
    ]


def timed(method: Callable[..., Any], key: str, sink: dict[str, float]) -> Callable[..., Any]:
    """``method`` with its wall time added to ``sink[key]`` on every call."""

    def shim(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            sink[key] += time.perf_counter() - start

    return shim


def run_setting(setting: Setting, repeats: int, warmup: int, seed: int) -> dict[str, list[float]]:
    """Per-rollout times in ms of each phase, over ``repeats`` rollouts after ``warmup``."""
    torch.manual_seed(seed)
    env = FakeVectorEnv(
        setting.num_envs,
        setting.observation_space,
        setting.action_space,
        done_prob=setting.done_prob,
        reward_prob=setting.reward_prob,
        seed=seed,
    )
    critic = setting.critic()
    critic.eval()

    def value_fn(obs: torch.Tensor) -> torch.Tensor:
        return critic(obs / setting.obs_scale)

    num_steps = 128
    wrapper = PomeVectorWrapper(
        env,
        value_fn,
        num_steps=num_steps,
        target=setting.target,
        frame_prediction=setting.frame_prediction,
        model_epochs=setting.model_epochs,
        seed=seed,
    )
    sink: dict[str, float] = defaultdict(float)
    wrapper._finish_rollout = timed(wrapper._finish_rollout, "finish", sink)
    wrapper._train_model = timed(wrapper._train_model, "train", sink)
    # Every value pass, the wrapper's (V(s_t), truncations) and the core's (predicted states).
    wrapper.value_fn = timed(wrapper.value_fn, "values", sink)
    original_evaluation = pome_core._model_evaluation
    if wrapper.dynamics_model is not None:
        evaluation = timed(original_evaluation, "model", sink)

        def model_evaluation(*args: Any, **kwargs: Any) -> Any:
            values_before = sink["values"]
            try:
                return evaluation(*args, **kwargs)
            finally:
                sink["values_in_model"] += sink["values"] - values_before

        pome_core._model_evaluation = model_evaluation  # compute_pome looks it up per call

    rng = np.random.default_rng(seed)
    obs, _ = wrapper.reset(seed=seed)
    times: dict[str, list[float]] = defaultdict(list)
    for rollout in range(warmup + repeats):
        sink.clear()
        for _ in range(num_steps):
            if setting.provide_values:
                with torch.no_grad():
                    wrapper.provide_values(value_fn(torch.as_tensor(obs).float()))
            actions = rng.integers(0, setting.action_space.n, size=setting.num_envs)
            obs, _, _, _, info = wrapper.step(actions)
        assert "pome" in info, "the rollout did not end where expected"
        if rollout < warmup:
            continue
        train = sink["train"]
        times["advantages"].append(1e3 * (sink["finish"] - train))
        times["· value passes"].append(1e3 * sink["values"])
        if wrapper.dynamics_model is not None:
            times["· model forward"].append(1e3 * (sink["model"] - sink["values_in_model"]))
        if setting.with_training:
            times["model training"].append(1e3 * train)
    wrapper.close()
    pome_core._model_evaluation = original_evaluation  # no shims piled up across settings
    return times


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed rollouts per setting")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rollouts first")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", choices=("atari", "cartpole"), default=None)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    info = machine_info()
    print(
        f"machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} with "
        f"{info['torch_threads']} threads, oneDNN {'on' if info['onednn'] else 'off'}, "
        f"python {info['python']}",
        flush=True,
    )
    rows = []
    start = time.perf_counter()
    for setting in settings():
        if args.only and not setting.shape.lower().startswith(args.only):
            continue
        label = setting.shape
        if setting.target != "pome":
            label += f", {setting.target} (no model)" if setting.target == "model_free" else ""
        source = "provided" if setting.provide_values else "not provided"
        for phase, ms in run_setting(setting, args.repeats, args.warmup, args.seed).items():
            if phase != "model training":
                phase = f"{phase} (V(s_t) {source})" if phase == "advantages" else phase
            rows.append(
                {
                    "shape": label,
                    "phase": phase,
                    "median_ms": statistics.median(ms),
                    "min_ms": min(ms),
                    "max_ms": max(ms),
                    "repeats": len(ms),
                }
            )
        print(f"  done: {label} ({source}), {time.perf_counter() - start:.0f} s", flush=True)

    print()
    print(f"| shape | phase | median ms (n={args.repeats}) | min | max |")
    print("|---|---|---:|---:|---:|")
    for row in rows:
        print(
            f"| {row['shape']} | {row['phase']} | {row['median_ms']:.1f} | "
            f"{row['min_ms']:.1f} | {row['max_ms']:.1f} |"
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"machine": info, "rows": rows}, indent=2))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
