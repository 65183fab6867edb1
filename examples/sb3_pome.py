"""Stable-Baselines3 PPO with POME advantages, on CartPole or an Atari game.

SB3's own ``PPO``, unmodified; :class:`wrappers.sb3.PomeCallback` replaces the advantages and
returns of each rollout with POME's and trains the dynamics model. ``--target model_free``
gives plain PPO (SB3's own GAE) for comparison.

    python examples/sb3_pome.py --env cartpole --timesteps 100000
    python examples/sb3_pome.py --env atari --game BreakoutNoFrameskip-v4 --timesteps 20000

The defaults are small budgets that finish in a minute or two on a CPU. At the end the script
saves the SB3 model and, beside it, the callback's state (``--save PATH`` writes ``PATH.zip``
and ``PATH.pome.pt``), and prints one summary line::

    final: env=cartpole target=pome timesteps=N episodes=E mean_last_20=R

Needs ``pip install -e ".[sb3]"``.
"""

from __future__ import annotations

import argparse
from collections import deque
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env

from wrappers.sb3 import TARGETS, PomeCallback, make_atari_vec_env

DEFAULT_TIMESTEPS = {"cartpole": 20_000, "atari": 4_096}


class EpisodeReturns(BaseCallback):
    """Keeps the returns of the finished episodes (SB3's ``Monitor`` puts them in
    ``info["episode"]``; for Atari that is the whole game, not one life)."""

    def __init__(self) -> None:
        super().__init__()
        self.returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
        return True


def make_model(args: argparse.Namespace) -> PPO:
    """PPO with rl-zoo's hyperparameters for CartPole-v1 and for Atari (smaller rollouts)."""
    if args.env == "cartpole":
        env = make_vec_env("CartPole-v1", n_envs=8, seed=args.seed)
        return PPO(
            "MlpPolicy",
            env,
            n_steps=32,
            batch_size=256,
            gae_lambda=0.8,
            gamma=0.98,
            n_epochs=20,
            ent_coef=0.0,
            learning_rate=lambda progress: 1e-3 * progress,
            clip_range=0.2,
            seed=args.seed,
            verbose=args.verbose,
            device="cpu",
        )
    env = make_atari_vec_env(args.game, n_envs=args.n_envs, seed=args.seed)
    return PPO(
        "CnnPolicy",
        env,
        n_steps=args.n_steps,
        n_epochs=4,
        batch_size=256,
        learning_rate=lambda progress: 2.5e-4 * progress,
        clip_range=0.1,
        vf_coef=0.5,
        ent_coef=0.01,
        seed=args.seed,
        verbose=args.verbose,
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=("cartpole", "atari"), default="cartpole")
    parser.add_argument("--game", default="BreakoutNoFrameskip-v4", help="the Atari env id")
    parser.add_argument("--timesteps", type=int, default=None, help="default: a small budget")
    parser.add_argument("--target", choices=TARGETS, default="pome")
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--alpha-schedule", choices=("constant", "linear"), default="constant")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--n-envs", type=int, default=8, help="Atari only")
    parser.add_argument("--n-steps", type=int, default=128, help="Atari only")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--save", default=None, help="write PATH.zip and PATH.pome.pt")
    parser.add_argument("--verbose", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    timesteps = args.timesteps if args.timesteps is not None else DEFAULT_TIMESTEPS[args.env]

    model = make_model(args)
    pome = PomeCallback(
        alpha=args.alpha,
        target=args.target,
        alpha_schedule=args.alpha_schedule,
        seed=args.seed,
        verbose=args.verbose,
    )
    episodes = EpisodeReturns()
    model.learn(timesteps, callback=CallbackList([pome, episodes]))

    if args.save:
        model.save(args.save)
        pome.save(f"{args.save}.pome.pt")
    last = deque(episodes.returns, maxlen=20)
    mean = float(np.mean(last)) if last else float("nan")
    result = pome.last_result
    summary = {
        "env": args.env,
        "target": args.target,
        "timesteps": int(model.num_timesteps),
        "episodes": len(episodes.returns),
        "mean_last_20": mean,
        "model_loss": float("nan") if result is None else result.model_loss,
    }
    print(
        f"final: env={args.env} target={args.target} timesteps={model.num_timesteps} "
        f"episodes={len(episodes.returns)} mean_last_20={mean:.2f}"
    )
    return summary


if __name__ == "__main__":
    main()
