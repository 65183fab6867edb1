"""The MuJoCo runs' final policy entropy per seed: each POME variant against PPO, decay against
constant α, and the clean critic against PPO and ``mujoco-pome``. For each pair, how many of
the variant's seeds end above every seed of the other preset and how many below every one, and
the exact two-sided Mann-Whitney U test of the two sets of seeds (5 against 5: the smallest p
it can give is 2/252 = 0.008). A seed's final entropy is ``losses/entropy`` of the last row of
its ``metrics.csv`` (the last iteration's).

    python docs/results/evidence2/entropy_ranks.py    # needs scipy (the [sweep] extra)
"""

from __future__ import annotations

import csv
from pathlib import Path

from scipy.stats import mannwhitneyu

RUNS = Path(__file__).resolve().parent / "runs" / "mujoco"
# (variant, the preset it is compared with)
PAIRS = (
    ("mujoco-decay", "mujoco-ppo"),
    ("mujoco-pome", "mujoco-ppo"),
    ("mujoco-decay", "mujoco-pome"),
    ("mujoco-pome-clean-critic", "mujoco-ppo"),
    ("mujoco-pome-clean-critic", "mujoco-pome"),
)
TASKS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4")
COLUMN = "losses/entropy"


def final_entropy(metrics: Path) -> float:
    """``losses/entropy`` of the last row of a run's ``metrics.csv`` that has it."""
    with metrics.open(newline="") as f:
        values = [row[COLUMN] for row in csv.DictReader(f) if row.get(COLUMN)]
    if not values:
        raise SystemExit(f"{metrics}: no {COLUMN} value")
    return float(values[-1])


def seeds(preset: str, task: str) -> list[float]:
    """Each seed's final entropy, in seed order; empty where the preset did not run the task."""
    paths = sorted(RUNS.glob(f"{preset}/{task}/seed*/metrics.csv"),
                   key=lambda p: int(p.parent.name.removeprefix("seed")))
    return [final_entropy(p) for p in paths]


def _number(value: float) -> str:
    """Three decimals, a negative one with the minus sign (U+2212) of the docs' tables."""
    return f"{value:.3f}".replace("-", "\u2212")


def main() -> None:
    print("| task | variant | against | variant's seeds | the other's range | above its max | "
          "below its min | U | p (exact, two-sided) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task in TASKS:
        for variant, other in PAIRS:
            mine, theirs = seeds(variant, task), seeds(other, task)
            if not mine or not theirs:
                continue
            test = mannwhitneyu(mine, theirs, alternative="two-sided", method="exact")
            above = sum(v > max(theirs) for v in mine)
            below = sum(v < min(theirs) for v in mine)
            listed = ", ".join(_number(v) for v in mine)
            print(f"| {task} | `{variant}` | `{other}` | {listed} | "
                  f"{_number(min(theirs))} to {_number(max(theirs))} | {above} of {len(mine)} | "
                  f"{below} of {len(mine)} | {test.statistic:.0f} | {test.pvalue:.3f} |")


if __name__ == "__main__":
    main()
