"""A uniform random policy's score on the MinAtar and MuJoCo tasks, for ``pome report``.

``pome report`` normalises a task's scores (for its IQM, mean and performance profile across
tasks) between a random policy's score and the best final score of the report's runs. This
script measures the random policy's score: each env is built by the project's own env factory
(:func:`pome_cli.envs.factory.make_envs`, what ``pome run`` uses, here with one env and the
settings of the family's PPO preset), reset once with ``--seed`` (SAME_STEP autoreset then
starts each next episode), and stepped with actions drawn uniformly from its action space by a
NumPy generator seeded with ``--seed``, until ``--episodes`` whole episodes have finished.
A task's random score is the mean raw return of those episodes (what ``episodes.csv`` calls a
game's score).

It writes ``env,random_score,episodes,seed`` (one row per env, its canonical id) to ``--out``:

    python bench/random_scores.py --episodes 100 --seed 0 \\
        --out pome_cli/reference_scores/random_scores.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from pome_cli.envs.factory import canonical_env_id, make_envs
from pome_cli.runs import config as config_mod

ENVS = {
    "MinAtar/Asterix-v1": "minatar-ppo",
    "MinAtar/Breakout-v1": "minatar-ppo",
    "MinAtar/Freeway-v1": "minatar-ppo",
    "MinAtar/Seaquest-v1": "minatar-ppo",
    "MinAtar/SpaceInvaders-v1": "minatar-ppo",
    "HalfCheetah-v4": "mujoco-ppo",
    "Hopper-v4": "mujoco-ppo",
    "Walker2d-v4": "mujoco-ppo",
}
"""The tasks, and the preset whose env settings they are built with."""


def uniform_action(space: Any, rng: np.random.Generator) -> np.ndarray:
    """One action drawn uniformly from a Discrete or bounded Box space, as a batch of one."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return np.array([space.start + rng.integers(space.n)])
    if isinstance(space, spaces.Box):
        return rng.uniform(space.low, space.high)[None].astype(space.dtype)
    raise TypeError(f"no uniform random action for {space}")


def random_returns(env_id: str, preset: str, episodes: int, seed: int) -> list[float]:
    """The raw returns of ``episodes`` whole episodes of uniform random actions on ``env_id``."""
    cfg = config_mod.resolve(preset, [], {"env.id": env_id, "env.num_envs": 1, "seed": seed})
    envs, _ = make_envs(cfg.env)
    rng = np.random.default_rng(seed)
    returns: list[float] = []
    try:
        envs.reset(seed=seed)
        while len(returns) < episodes:
            _, _, _, _, info = envs.step(uniform_action(envs.single_action_space, rng))
            if "episode" in info and info["_episode"][0]:
                returns.append(float(info["episode"]["r"][0]))
    finally:
        envs.close()
    return returns


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="whole episodes per env")
    parser.add_argument("--seed", type=int, default=0, help="env reset and action seed")
    parser.add_argument("--envs", default=",".join(ENVS), help="comma-separated env ids")
    parser.add_argument("--out", type=Path, default=None, help="CSV to write (default: stdout)")
    args = parser.parse_args(argv)
    rows = []
    for env_id in args.envs.split(","):
        start = time.perf_counter()
        returns = random_returns(env_id, ENVS.get(env_id, "mujoco-ppo"), args.episodes,
                                 args.seed)
        rows.append([canonical_env_id(env_id), repr(float(np.mean(returns))), len(returns),
                     args.seed])
        print(f"{env_id}: {np.mean(returns):.4g} ± {np.std(returns, ddof=1):.3g} (std) over "
              f"{len(returns)} episodes, {time.perf_counter() - start:.1f}s", file=sys.stderr)
    out = args.out.open("w", newline="") if args.out else sys.stdout
    try:
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["env", "random_score", "episodes", "seed"])
        writer.writerows(rows)
    finally:
        if args.out:
            out.close()


if __name__ == "__main__":
    main()
