"""``pome report`` on a committed result folder: run directories with ``config.yaml`` and the
CSVs only (checkpoints are never committed)."""

from __future__ import annotations

import shutil
from pathlib import Path

from pome_cli.experiments.report import find_runs

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "docs" / "results" / "mujoco" / "runs"


def test_a_committed_run_that_reached_its_steps_is_finished(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    shutil.copytree(COMMITTED / "mujoco-ppo" / "HalfCheetah-v4" / "seed1",
                    runs / "mujoco-ppo" / "HalfCheetah-v4" / "seed1")
    found, _ = find_runs(runs)
    assert [(r.preset, r.env, r.seed, r.status) for r in found] == [
        ("mujoco-ppo", "HalfCheetah-v4", 1, "finished")]
    # Cut short, the same folder is incomplete; with a checkpoints/ directory (a live run
    # directory) only final.pt says finished.
    metrics = runs / "mujoco-ppo" / "HalfCheetah-v4" / "seed1" / "metrics.csv"
    lines = metrics.read_text().splitlines()
    metrics.write_text("\n".join(lines[:-1]) + "\n")
    assert find_runs(runs)[0][0].status == "incomplete"
    metrics.write_text("\n".join(lines) + "\n")
    (metrics.parent / "checkpoints").mkdir()
    assert find_runs(runs)[0][0].status == "incomplete"
