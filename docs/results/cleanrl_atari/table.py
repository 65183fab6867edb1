"""The CleanRL comparison's table from the committed runs: per implementation, each seed's
final score (the mean raw score of its last 100 games, as ``pome report`` takes it), their
mean with a 95 % percentile-bootstrap CI over seeds, the sample standard deviation, and an
exact two-sided Mann-Whitney U test of the two implementations' seeds.

    python docs/results/cleanrl_atari/table.py      # from the repository root
"""

from __future__ import annotations

import csv
import statistics
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

RUNS = Path(__file__).resolve().parent / "runs"
LAST_GAMES = 100
IMPLEMENTATIONS = {"atari-ppo": "ours, `atari-ppo`", "cleanrl-ppo_atari": "CleanRL `ppo_atari.py`"}


def final_score(episodes: Path) -> float:
    with episodes.open(newline="") as f:
        scores = [float(row["score"]) for row in csv.DictReader(f)]
    tail = scores[-LAST_GAMES:]
    return sum(tail) / len(tail)


def bootstrap_ci(values: list[float], rng: np.random.Generator,
                 resamples: int = 10_000) -> tuple[float, float]:
    """The 95 % percentile-bootstrap interval of the mean over ``values``."""
    data = np.asarray(values)
    means = data[rng.integers(0, len(data), size=(resamples, len(data)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def scores_of(name: str) -> dict[int, float]:
    paths = sorted(RUNS.glob(f"{name}/Breakout/seed*/episodes.csv"),
                   key=lambda p: int(p.parent.name.removeprefix("seed")))
    return {int(p.parent.name.removeprefix("seed")): final_score(p) for p in paths}


def main() -> None:
    rng = np.random.default_rng(0)
    print("| implementation | seeds | mean [95 % CI] | std | per seed |")
    print("|---|---|---|---|---|")
    found = {}
    for name, label in IMPLEMENTATIONS.items():
        scores = scores_of(name)
        if not scores:
            continue
        found[name] = scores
        values = list(scores.values())
        low, high = bootstrap_ci(values, rng)
        std = statistics.stdev(values) if len(values) > 1 else float("nan")
        per_seed = ", ".join(f"{k}: {v:.2f}" for k, v in scores.items())
        print(f"| {label} | {len(values)} | {statistics.mean(values):.2f} "
              f"[{low:.2f}, {high:.2f}] | {std:.2f} | {per_seed} |")
    if len(found) == 2 and min(len(v) for v in found.values()) > 1:
        ours, theirs = (list(found[n].values()) for n in IMPLEMENTATIONS)
        test = mannwhitneyu(theirs, ours, alternative="two-sided", method="exact")
        share = test.statistic / (len(ours) * len(theirs))
        print(f"\nCleanRL's seeds over ours: U = {test.statistic:.0f}, "
              f"P(CleanRL run > our run) = {share:.2f}, exact two-sided p = {test.pvalue:.3f}")


if __name__ == "__main__":
    main()
