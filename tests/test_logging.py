"""What a run logs: CSVs, TensorBoard scalars, W&B offline without credentials."""

from __future__ import annotations

import csv
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def test_metrics_episodes_and_tensorboard(cartpole_run: Path):
    with (cartpole_run / "episodes.csv").open() as f:
        episodes = list(csv.DictReader(f))
    assert episodes and list(episodes[0]) == ["global_step", "score", "length"]
    # CartPole pays 1 per step: every game's score equals its length.
    assert all(float(e["score"]) == float(e["length"]) for e in episodes)
    with (cartpole_run / "metrics.csv").open() as f:
        metrics = list(csv.DictReader(f))
    assert [int(m["global_step"]) for m in metrics] == [512, 1024]
    acc = EventAccumulator(str(cartpole_run / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("charts/episodic_return", "charts/SPS", "losses/value_loss",
                "losses/approx_kl", "losses/explained_variance", "pome/bonus_mean",
                "pome/discrepancy_median", "pome/alpha", "pome/model_loss"):
        assert tag in tags, tag
    returns = [e.value for e in acc.Scalars("charts/episodic_return")]
    assert returns == [float(e["score"]) for e in episodes]


def test_track_runs_wandb_offline_without_credentials(pome, tmp_path: Path):
    home = tmp_path / "home"
    home.mkdir()
    run_dir = tmp_path / "run"
    env = {"HOME": str(home), "NETRC": str(home / "netrc")}
    proc = pome("run", "--preset", "cartpole-ppo", "--total-timesteps", "1024", "--run-dir",
                str(run_dir), "--track", env=env, unset=("WANDB_API_KEY", "WANDB_MODE"),
                timeout=180)
    assert proc.returncode == 0, proc.stderr
    offline = list((run_dir / "wandb").glob("offline-run-*"))
    assert len(offline) == 1
    assert any(offline[0].rglob("*.wandb"))
