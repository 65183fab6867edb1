"""A MiniGrid run through the CLI: ``pome run --preset minigrid-ppo``, ``pome eval`` with a
video of MiniGrid's RGB render, and ``--resume`` after a SIGTERM."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pome_cli.runs.checkpoint import load_checkpoint
from tests.helpers import generous

pytest.importorskip("minigrid")

ENV = "MiniGrid-DoorKey-5x5-v0"


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def minigrid_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, int, str]:
    """``minigrid-ppo`` for four iterations (16 envs × 128 steps), stopped by SIGTERM after
    its first and resumed: the run directory, the first start's stderr, the iteration it
    stopped at and the resumed start's stderr."""
    from tests.helpers import run_pome

    run_dir = tmp_path_factory.mktemp("minigrid") / "run"
    args = ["run", "--preset", "minigrid-ppo", "--env", ENV, "--total-timesteps", "8192",
            "checkpoint_every=1", "--run-dir", str(run_dir)]
    proc = subprocess.Popen([sys.executable, "-m", "pome_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    metrics = run_dir / "metrics.csv"
    deadline = time.monotonic() + generous(120)
    try:
        while not (metrics.exists() and len(metrics.read_text().splitlines()) > 1):
            if proc.poll() is not None:
                pytest.fail(f"run ended before it could be interrupted: {proc.stderr.read()}")
            if time.monotonic() > deadline:
                pytest.fail("the run logged no iteration in time, so it was not interrupted")
            time.sleep(0.05)
    except BaseException:
        proc.kill()
        proc.communicate()
        raise
    proc.send_signal(signal.SIGTERM)
    _, first = proc.communicate(timeout=generous(120))
    assert proc.returncode == 128 + signal.SIGTERM, first
    stopped_at = load_checkpoint(run_dir / "checkpoints" / "latest.pt")["iteration"]
    resumed = run_pome("run", "--resume", str(run_dir))
    assert resumed.returncode == 0, resumed.stderr
    return run_dir, first, stopped_at, resumed.stderr


def test_a_minigrid_run_trains_the_acmodel_and_logs_success(minigrid_run) -> None:
    run_dir, stderr, _, _ = minigrid_run
    assert f"env {ENV} (minigrid, 16 envs) | obs (7, 7, 3) uint8 | actions 7" in stderr
    assert "agent 19,384 params" in stderr  # rl-starter-files' ACModel on a 7×7×3 view
    metrics = rows(run_dir / "metrics.csv")
    assert [r["global_step"] for r in metrics] == ["2048", "4096", "6144", "8192"]
    assert {r["charts/learning_rate"] for r in metrics} == {"0.001"}  # not annealed
    games = rows(run_dir / "episodes.csv")
    assert games and list(games[0]) == ["global_step", "score", "length", "success"]
    for game in games:
        assert game["success"] == ("1" if float(game["score"]) > 0 else "0"), game
        # DoorKey-5x5 gives up at max_steps = 10 · 5² = 250 steps, as a truncation.
        assert int(game["length"]) <= 250
    assert any(game["length"] == "250" for game in games)


def test_a_minigrid_run_resumes_after_sigterm(minigrid_run) -> None:
    run_dir, _, stopped_at, resumed = minigrid_run
    assert 1 <= stopped_at < 4
    assert f"resuming {run_dir} at iteration {stopped_at}" in resumed
    assert [r["iteration"] for r in rows(run_dir / "metrics.csv")] == ["1", "2", "3", "4"]
    assert load_checkpoint(run_dir / "checkpoints" / "final.pt")["global_step"] == 8192
    games = rows(run_dir / "episodes.csv")
    steps = [int(g["global_step"]) for g in games]
    assert steps == sorted(steps) and steps[-1] <= 8192


def test_eval_writes_a_video_of_minigrid_s_render(pome, minigrid_run) -> None:
    import imageio.v3 as iio

    run_dir, *_ = minigrid_run
    video = run_dir / "game.mp4"
    proc = pome("eval", str(run_dir / "checkpoints" / "final.pt"), "--episodes", "1",
                "--video", str(video))
    assert proc.returncode == 0, proc.stderr
    assert f"video: {video} (game 1 of 1" in proc.stdout
    frames = iio.imread(video)
    # MiniGrid's rgb_array render: the 5×5 grid at 32 pixels a tile (160×160, padded to a
    # multiple of 16 by the encoder where needed), not the 7×7 view.
    assert frames.ndim == 4 and frames.shape[1:] == (160, 160, 3), frames.shape
    assert frames.std() > 0
