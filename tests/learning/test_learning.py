"""Learning checks (slow): the CartPole presets learn CartPole within their budgets (the last 100
games average at least 200 and 4 times the first 100)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tests.helpers import generous


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["cartpole-ppo", "cartpole-pome"])
def test_cartpole_presets_learn(pome, preset: str, tmp_path: Path):
    run_dir = tmp_path / preset
    proc = pome("run", "--preset", preset, "--seed", "1", "--run-dir", str(run_dir),
                timeout=generous(600))
    assert proc.returncode == 0, proc.stderr
    with (run_dir / "episodes.csv").open() as f:
        scores = [float(row["score"]) for row in csv.DictReader(f)]
    # Learnt, not a level one seed's trajectory reaches: chaos moves a run's end between
    # torch builds and CPUs (with α held at 0.1, pome.alpha_schedule=constant, seed 1 on
    # torch 2.16, AMD EPYC: its best 20 games average 441, its last 20 272; both presets end
    # at 500 there, docs/results/first_run/). A random policy scores about 22.
    first100, last100 = sum(scores[:100]) / 100, sum(scores[-100:]) / 100
    print(f"{preset}: {len(scores)} games, first 100: {first100:.1f}, last 100: {last100:.1f}")
    assert last100 >= 200 and last100 >= 4 * first100
