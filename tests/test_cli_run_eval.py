"""`pome run` and `pome eval` end to end, as a user would type them."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

from pome_cli.envs import paper_games

ATARI_PRESETS = ["atari-ppo", "atari-decay", "atari-nondecay", "atari-model-based"]


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_atari_nondecay_run_then_eval(pome, tmp_path: Path):
    run_dir = tmp_path / "seaquest"
    proc = pome(
        "run",
        "--preset",
        "atari-nondecay",
        "--env",
        "Seaquest",
        "--total-timesteps",
        "2048",
        "--run-dir",
        str(run_dir),
        "--seed",
        "3",
    )
    assert proc.returncode == 0, proc.stderr
    assert (run_dir / "checkpoints" / "final.pt").is_file()
    assert (run_dir / "checkpoints" / "latest.pt").is_file()
    assert any((run_dir / "tensorboard").iterdir())
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["env"]["id"] == "Seaquest" and config["seed"] == 3
    assert config["pome"]["target"] == "pome" and config["pome"]["alpha"] == 0.1
    rows = read_csv(run_dir / "metrics.csv")
    assert next(iter(rows[0])) == "global_step"
    assert [int(r["global_step"]) for r in rows] == [1024, 2048]
    for name in (
        "charts/SPS",
        "losses/value_loss",
        "losses/policy_loss",
        "losses/entropy",
        "losses/approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
        "pome/bonus_mean",
        "pome/discrepancy_median",
        "pome/alpha",
        "pome/model_loss",
    ):
        assert name in rows[0]
    assert float(rows[0]["pome/alpha"]) == pytest.approx(0.1)
    assert float(rows[0]["pome/model_loss"]) > 0
    assert (
        read_csv(run_dir / "episodes.csv") == [] or "score" in read_csv(run_dir / "episodes.csv")[0]
    )

    out = tmp_path / "eval.json"
    video = tmp_path / "game.gif"
    proc = pome(
        "eval",
        str(run_dir / "checkpoints" / "final.pt"),
        "--episodes",
        "1",
        "--json",
        str(out),
        "--video",
        str(video),
    )
    assert proc.returncode == 0, proc.stderr
    assert "mean ± std" in proc.stdout
    result = json.loads(out.read_text())
    assert result["episodes"] == 1 and len(result["scores"]) == 1
    assert result["env"] == "Seaquest" and result["global_step"] == 2048
    assert result["mean_length"] > 0
    assert video.stat().st_size > 1000


@pytest.mark.parametrize("preset", ATARI_PRESETS)
def test_atari_presets_dry_run(pome, preset: str, tmp_path: Path):
    proc = pome("run", "--preset", preset, "--env", "Breakout", "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "env Breakout (atari, 8 envs) | obs (4, 84, 84) uint8 | actions 4" in proc.stdout
    config = yaml.safe_load(proc.stdout.split("# derived")[0])
    expected_target = {"atari-ppo": "model_free", "atari-model-based": "model_based"}.get(
        preset, "pome"
    )
    assert config["pome"]["target"] == expected_target
    assert config["ppo"]["total_timesteps"] == 10_000_000
    assert config["ppo"]["clip_coef"] == 0.1 and config["ppo"]["vf_coef"] == 1.0
    assert config["pome"]["model_loss_coef"] == 2.0
    assert "batch_size=1024 minibatch_size=256 num_iterations=9765" in proc.stdout
    assert not list(tmp_path.iterdir()), "a dry run writes nothing"


def test_decay_preset_anneals_alpha(pome):
    proc = pome("presets", "show", "atari-decay")
    assert proc.returncode == 0
    config = yaml.safe_load(proc.stdout)
    assert config["pome"]["alpha"] == 0.1 and config["pome"]["alpha_schedule"] == "linear"


def test_presets_and_envs_listings(pome):
    proc = pome("presets")
    assert proc.returncode == 0
    names = [line.split()[0] for line in proc.stdout.splitlines()]
    assert names == sorted(
        [
            "atari-ppo",
            "atari-decay",
            "atari-nondecay",
            "atari-model-based",
            "cartpole-ppo",
            "cartpole-pome",
            "minatar-ppo",
            "minatar-pome",
        ]
    )
    proc = pome("envs")
    assert proc.returncode == 0
    for game in ("Seaquest", "MontezumaRevenge", "UpNDown", "MinAtar/Breakout-v1", "CartPole-v1"):
        assert f"  {game}\n" in proc.stdout
    listed = [line.strip() for line in proc.stdout.splitlines() if line.startswith("  ")]
    assert set(paper_games()) <= set(listed)


def test_cartpole_eval_deterministic_json(pome, cartpole_run: Path, tmp_path: Path):
    out = tmp_path / "r.json"
    proc = pome(
        "eval",
        str(cartpole_run / "checkpoints" / "final.pt"),
        "--episodes",
        "3",
        "--deterministic",
        "--json",
        str(out),
        "--seed",
        "5",
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["deterministic"] is True and result["episodes"] == 3
    assert result["scores"] == [float(n) for n in result["lengths"]]  # CartPole: +1 per step


@pytest.mark.slow
@pytest.mark.parametrize("game", paper_games())
def test_every_paper_game_dry_runs(pome, game: str, tmp_path: Path):
    proc = pome("run", "--preset", "atari-nondecay", "--env", game, "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"env {game} (atari" in proc.stdout
