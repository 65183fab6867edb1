"""`pome run` and `pome eval` end to end, as a user would type them."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pome_cli.envs.factory import paper_games
from pome_cli.learning.distributions import CATEGORICAL
from tests.helpers import pome_in_process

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
        "env.max_episode_frames=400",  # games of 100 steps, so that some end in the run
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
    # L_T summed over the stack: a model that copies the frames is already this close, and
    # the old per-pixel mean (about 28,000 times smaller) could not reach the bound.
    assert 1e-3 < float(rows[0]["pome/model_loss"]) < 1e3
    # The bonus's size: at most α times the TD error by the clip; ε's parts are logged too.
    for row in rows:
        assert 0 < float(row["pome/bonus_to_td_ratio"]) <= 0.1 + 1e-6
        assert 0 <= float(row["pome/clip_share"]) <= 1
        assert float(row["pome/reward_discrepancy"]) >= 0
        assert float(row["pome/value_discrepancy"]) > 0
    episodes = read_csv(run_dir / "episodes.csv")
    assert len(episodes) >= 8  # every env finished at least one 100-step game
    for row in episodes:
        assert float(row["score"]) % 20 == 0  # raw Seaquest points, not clipped rewards
        assert int(row["length"]) == 100

    out = tmp_path / "eval.json"
    video = tmp_path / "game.mp4"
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
    assert result["mean_length"] == 100
    import imageio.v3 as iio

    frames = iio.imread(video)  # (frames, H, W, 3)
    # The emulator's RGB screen, one frame at the reset and one per step of the game.
    assert frames.shape == (result["lengths"][0] + 1, 210, 160, 3)
    assert np.abs(frames[..., 0].astype(int) - frames[..., 2]).max() > 30  # not grayscale


def test_eval_score_is_the_summed_raw_reward(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The score of a game equals the emulator's unclipped rewards summed until game over."""
    import ale_py.vector_env

    from pome_cli.learning.evaluate import evaluate_checkpoint
    from pome_cli.learning.learner import PPOTrainer
    from pome_cli.runs import config as config_mod
    from pome_cli.runs.checkpoint import save_checkpoint

    cfg = config_mod.resolve("atari-ppo", ["env.num_envs=1", "env.max_episode_frames=800"],
                             {"env.id": "Seaquest", "ppo.total_timesteps": 128})
    trainer = PPOTrainer(cfg)
    ckpt = tmp_path / "c.pt"
    save_checkpoint(ckpt, trainer.state_dict())
    trainer.close()
    raw: list[float] = []
    original = ale_py.vector_env.AtariVectorEnv.step

    def spy(self, actions):
        out = original(self, actions)
        raw.append(float(out[1][0]))
        return out

    monkeypatch.setattr(ale_py.vector_env.AtariVectorEnv, "step", spy)
    result = evaluate_checkpoint(ckpt, episodes=1, seed=5)
    assert result.lengths == [len(raw)] == [200]
    assert result.scores == [sum(raw)]


# The main job and the baseline in the default suite; every preset's config is also checked
# in-process by tests/learning/test_ppo2_protocol.py::test_paper_presets_use_the_ppo2_protocol.
@pytest.mark.parametrize(
    "preset",
    [p if p in ("atari-ppo", "atari-nondecay") else pytest.param(p, marks=pytest.mark.slow)
     for p in ATARI_PRESETS],
)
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
            "minatar-decay",
            "minigrid-ppo",
            "mujoco-ppo",
            "mujoco-pome",
            "mujoco-decay",
        ]
    )
    proc = pome("envs")
    assert proc.returncode == 0
    for game in ("Seaquest", "MontezumaRevenge", "UpNDown", "MinAtar/Breakout-v1",
                 "MiniGrid-DoorKey-5x5-v0", "CartPole-v1"):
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


def test_deterministic_eval_plays_the_greedy_policy(
    cartpole_run: Path, monkeypatch: pytest.MonkeyPatch
):
    from pome_cli.learning.evaluate import evaluate_checkpoint

    final = cartpole_run / "checkpoints" / "final.pt"
    greedy = evaluate_checkpoint(final, episodes=3, seed=5, deterministic=True)
    again = evaluate_checkpoint(final, episodes=3, seed=5, deterministic=True)
    assert (again.scores, again.lengths) == (greedy.scores, greedy.lengths)

    def no_sampling(*args: object) -> None:
        raise AssertionError("a deterministic evaluation sampled an action")

    monkeypatch.setattr(CATEGORICAL.__class__, "sample", no_sampling)
    assert evaluate_checkpoint(final, episodes=3, seed=5, deterministic=True).lengths == (
        greedy.lengths
    )
    monkeypatch.setattr(CATEGORICAL.__class__, "sample",
                        lambda self, logits, g: (logits.argmax(-1), None))
    assert evaluate_checkpoint(final, episodes=3, seed=5, deterministic=False).lengths == (
        greedy.lengths
    )
    monkeypatch.undo()
    sampled = evaluate_checkpoint(final, episodes=3, seed=5, deterministic=False)
    assert sampled.deterministic is False and sampled.lengths != greedy.lengths


@pytest.mark.slow
@pytest.mark.parametrize("game", paper_games())
def test_every_paper_game_dry_runs(pome, game: str, tmp_path: Path):
    proc = pome("run", "--preset", "atari-nondecay", "--env", game, "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"env {game} (atari" in proc.stdout


# ---------------------------------------------------------------- step budget rounding
def test_a_budget_of_no_whole_rollouts_is_said_and_recorded(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    # cartpole: 4 envs × 128 steps = 512 a rollout; 1,000 steps are one rollout.
    code, _, err = pome_in_process("run", "--preset", "cartpole-ppo", "--total-timesteps",
                                   "1000", "--run-dir", str(run_dir))
    assert code == 0, err
    assert "ppo.total_timesteps 1,000 → 512 steps: 1 iterations of 512" in err
    text = (run_dir / "config.yaml").read_text()
    assert yaml.safe_load(text)["ppo"]["total_timesteps"] == 1000  # what was asked
    assert "planned_timesteps=512" in text.splitlines()[-1]  # what runs
    assert "finished 512 steps" in err


def test_dry_run_names_the_planned_steps() -> None:
    code, out, err = pome_in_process("run", "--preset", "cartpole-ppo", "--total-timesteps",
                                     "50000", "--dry-run")
    assert code == 0, err
    assert "num_iterations=97 planned_timesteps=49664" in out
    assert "50,000 → 49,664 steps: 97 iterations of 512" in err
