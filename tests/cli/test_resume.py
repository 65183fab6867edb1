"""Interrupting and resuming a run, seeding, and checkpoints on disk."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pome_cli.runs.checkpoint import load_checkpoint, save_checkpoint
from pome_cli.runs.errors import UserError
from tests.helpers import generous

# 100 iterations of 2 envs x 16 steps: a run of a few seconds.
SMALL = ["--preset", "cartpole-pome", "--total-timesteps", "3200", "env.num_envs=2",
         "ppo.num_steps=16", "pome.alpha_schedule=linear", "checkpoint_every=10"]
SCHEDULE = ("global_step", "iteration", "charts/learning_rate", "pome/alpha")
VOLATILE = ("charts/SPS", "time/rollout_s", "time/env_s", "time/policy_s",
            "time/advantages_s", "time/model_train_s", "time/update_s", "time/model_fit_wait_s")


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "pome_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def interrupt_after(run_dir: Path, sig: int, min_rows: int = 3,
                    wait_s: float = generous(120)) -> subprocess.CompletedProcess:
    """Starts a run, and signals it once its metrics.csv has more than ``min_rows`` rows.

    The signal is sent only after that positive sign that the run is training (its handlers
    are installed by then); a run that never gets there fails the test, it is not signalled.
    """
    proc = start(["run", *SMALL, "--run-dir", str(run_dir)])
    metrics = run_dir / "metrics.csv"
    deadline = time.monotonic() + wait_s
    try:
        while not (metrics.exists() and len(metrics.read_text().splitlines()) > min_rows):
            if proc.poll() is not None:
                pytest.fail(f"run ended before it could be interrupted: {proc.stderr.read()}")
            if time.monotonic() > deadline:
                pytest.fail(f"the run logged no {min_rows} iterations within {wait_s:g}s, so "
                            "it was not interrupted")
            time.sleep(0.05)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raise
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=generous(120))
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    from tests.helpers import run_pome

    run_dir = tmp_path_factory.mktemp("straight") / "run"
    proc = run_pome("run", *SMALL, "--run-dir", str(run_dir))
    assert proc.returncode == 0, proc.stderr
    return rows(run_dir / "metrics.csv")


# SIGINT and SIGTERM share one handler: SIGTERM (what schedulers send) in the default suite.
@pytest.mark.parametrize(
    "sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM]
)
def test_interrupt_then_resume_continues_the_schedules(pome, tmp_path, uninterrupted, sig):
    run_dir = tmp_path / "run"
    proc = interrupt_after(run_dir, sig)
    assert proc.returncode == 128 + sig, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"pome run --resume {run_dir}" in proc.stderr
    # Said at once, before the run's own closing line.
    notice = f"{signal.Signals(sig).name}: stopping: the run ends after its current iteration"
    assert notice in proc.stderr
    assert proc.stderr.index(notice) < proc.stderr.index("interrupted by")
    latest = run_dir / "checkpoints" / "latest.pt"
    assert latest.is_file() and not (run_dir / "checkpoints" / "final.pt").exists()
    stopped_at = load_checkpoint(latest)["iteration"]
    assert 1 <= stopped_at < 100

    resumed = pome("run", "--resume", str(run_dir))
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {run_dir} at iteration {stopped_at}" in resumed.stderr
    got = rows(run_dir / "metrics.csv")
    assert [r["iteration"] for r in got] == [str(i) for i in range(1, 101)]
    for column in SCHEDULE:
        assert [r[column] for r in got] == [r[column] for r in uninterrupted], column
    assert load_checkpoint(run_dir / "checkpoints" / "final.pt")["global_step"] == 3200
    # Every logged game is before the final step, none duplicated across the restart.
    episodes = rows(run_dir / "episodes.csv")
    steps = [int(e["global_step"]) for e in episodes]
    assert steps == sorted(steps) and steps[-1] <= 3200

    again = pome("run", "--resume", str(run_dir))
    assert again.returncode == 0 and "already finished" in again.stdout


def test_resumed_schedules_match_the_formula(uninterrupted):
    n = 100
    for k, row in enumerate(uninterrupted, start=1):
        frac = 1.0 - (k - 1.0) / n
        assert int(row["global_step"]) == 32 * k
        assert float(row["charts/learning_rate"]) == pytest.approx(1e-3 * frac, rel=1e-12)
        assert float(row["pome/alpha"]) == pytest.approx(0.1 * frac, rel=1e-6)


def test_truncated_checkpoint_is_reported_not_loaded(pome, tmp_path: Path):
    run_dir = tmp_path / "run"
    interrupt_after(run_dir, signal.SIGINT)
    latest = run_dir / "checkpoints" / "latest.pt"
    data = latest.read_bytes()
    latest.write_bytes(data[: len(data) // 2])
    proc = pome("run", "--resume", str(run_dir))
    assert proc.returncode == 2
    assert "is truncated at" in proc.stderr and "Traceback" not in proc.stderr
    assert latest.read_bytes() == data[: len(data) // 2], "a bad checkpoint is left as it was"
    proc = pome("eval", str(latest))
    assert proc.returncode == 2 and "is truncated at" in proc.stderr


def test_same_seed_same_metrics(pome, tmp_path: Path):
    args = ["run", "--preset", "cartpole-pome", "--total-timesteps", "1536", "--seed", "7"]
    first = pome(*args, "--run-dir", str(tmp_path / "a"))
    second = pome(*args, "--run-dir", str(tmp_path / "b"))
    other = pome("run", "--preset", "cartpole-pome", "--total-timesteps", "1536", "--seed", "8",
                 "--run-dir", str(tmp_path / "c"))
    assert first.returncode == second.returncode == other.returncode == 0

    def stable(run: str) -> list[dict[str, str]]:
        return [{k: v for k, v in r.items() if k not in VOLATILE}
                for r in rows(tmp_path / run / "metrics.csv")]

    assert len(stable("a")) == 3
    assert stable("a") == stable("b")
    assert stable("a") != stable("c")
    assert (tmp_path / "a" / "episodes.csv").read_text() == (
        tmp_path / "b" / "episodes.csv").read_text()


def test_checkpoint_write_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "latest.pt"
    save_checkpoint(path, {"config": {}, "agent": {}, "optimizer": {}, "wrapper": {},
                           "global_step": 1, "iteration": 1})
    before = path.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint(path, {"config": {}, "agent": {}, "optimizer": {}, "wrapper": {},
                               "global_step": 2, "iteration": 2})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt"]
    assert load_checkpoint(path)["global_step"] == 1


def test_incomplete_checkpoint_is_refused(tmp_path: Path):
    path = tmp_path / "x.pt"
    torch.save({"format": "pome-checkpoint-1", "config": {}}, path)
    with pytest.raises(UserError, match="incomplete"):
        load_checkpoint(path)
