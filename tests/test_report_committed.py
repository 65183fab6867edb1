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


def test_the_report_gives_the_bonus_size_of_the_runs_that_logged_it(tmp_path: Path) -> None:
    import csv

    from pome_cli.experiments.report import write_report

    runs = tmp_path / "runs"
    for seed in (1, 2):
        shutil.copytree(COMMITTED / "mujoco-ppo" / "HalfCheetah-v4" / "seed1",
                        runs / "mujoco-pome" / "HalfCheetah-v4" / f"seed{seed}")
        metrics = runs / "mujoco-pome" / "HalfCheetah-v4" / f"seed{seed}" / "metrics.csv"
        with metrics.open(newline="") as f:
            rows = list(csv.DictReader(f))
        for i, row in enumerate(rows):  # the ratio: 0.01·seed on even, 0.03·seed on odd rows
            row["pome/bonus_to_td_ratio"] = str((0.01 if i % 2 == 0 else 0.03) * seed)
            row["pome/clip_share"] = "0.25"
            row["pome/reward_discrepancy"] = "nan"  # logged as NaN: left out
            row["pome/value_discrepancy"] = "0.5"
        with metrics.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    shutil.copytree(COMMITTED / "mujoco-ppo" / "HalfCheetah-v4" / "seed1",
                    runs / "mujoco-ppo" / "HalfCheetah-v4" / "seed1")  # logged none
    text = (write_report(runs, out=tmp_path / "out").files[0]).read_text()
    section = text.split("## The bonus's size", 1)[1].split("##", 1)[0]
    # Seed means 0.02 and 0.04 (an even number of rows), their mean 0.03.
    assert len(rows) % 2 == 0
    assert "| HalfCheetah-v4 | mujoco-pome | 2 | 0.03 | 0.25 | — | 0.5 |" in section
    assert "mujoco-ppo" not in section
