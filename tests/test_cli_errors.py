"""Bad input gets one clear line on stderr and exit code 2, never a traceback."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import torch

from tests.helpers import pome_in_process, run_pome


@pytest.fixture
def pome():
    """``pome ARGS`` in this process (the subprocess tests below keep one real exec per case)."""

    def call(*args: str) -> subprocess.CompletedProcess[str]:
        code, out, err = pome_in_process(*args)
        return subprocess.CompletedProcess(args, code, out, err)

    return call


def assert_clean_error(proc, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_unknown_preset_lists_known_ones(pome):
    proc = pome("run", "--preset", "atari-nondecy", "--dry-run")
    assert_clean_error(proc, "unknown preset 'atari-nondecy'", "atari-nondecay", "cartpole-ppo")


def test_unknown_env_suggests_close_names(pome):
    proc = pome("run", "--preset", "atari-ppo", "--env", "Seaquset", "--dry-run")
    assert_clean_error(proc, "unknown environment 'Seaquset'", "did you mean", "eaquest")


def test_unknown_config_key_did_you_mean(pome):
    proc = pome("run", "--preset", "cartpole-ppo", "--dry-run", "ppo.num_step=64")
    assert_clean_error(proc, "unknown config key 'ppo.num_step'", "did you mean 'ppo.num_steps'")


def test_unknown_group_key(pome):
    proc = pome("run", "--preset", "cartpole-ppo", "--dry-run", "pomme.alpha=0.2")
    assert_clean_error(proc, "unknown config key 'pomme.alpha'", "pome.alpha")


def test_wrong_value_type(pome):
    proc = pome("run", "--preset", "cartpole-ppo", "--dry-run", "ppo.num_steps=many")
    assert_clean_error(proc, "ppo.num_steps", "wrong type")


def test_invalid_value(pome):
    proc = pome("run", "--preset", "cartpole-ppo", "--dry-run", "ppo.gamma=1.5")
    assert_clean_error(proc, "ppo.gamma must be in [0, 1]")


def test_override_without_equals(pome):
    proc = pome("run", "--preset", "cartpole-ppo", "--dry-run", "ppo.num_steps")
    assert_clean_error(proc, "not of the form KEY=VALUE")


def test_bad_option_value(pome):
    proc = pome("run", "--seed", "abc", "--dry-run")
    assert_clean_error(proc, "--seed")


def test_missing_checkpoint(pome, tmp_path: Path):
    proc = pome("eval", str(tmp_path / "nope.pt"))
    assert_clean_error(proc, "checkpoint not found")


def test_corrupt_checkpoint(pome, tmp_path: Path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"this is not a checkpoint at all")
    assert_clean_error(pome("eval", str(bad)), "is not a pome checkpoint (not a PyTorch")


def test_foreign_checkpoint(pome, tmp_path: Path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    assert_clean_error(pome("eval", str(foreign)), "not a pome checkpoint")


def test_incompatible_checkpoint(pome, tmp_path: Path, cartpole_run: Path):
    state = torch.load(cartpole_run / "checkpoints" / "final.pt", weights_only=True)
    state["config"]["env"]["id"] = "Acrobot-v1"  # a different observation space
    other = tmp_path / "other.pt"
    torch.save(state, other)
    assert_clean_error(pome("eval", str(other)), "does not fit")


def test_resume_of_a_directory_that_is_not_a_run(pome, tmp_path: Path):
    (tmp_path / "somefile.txt").write_text("hello")
    assert_clean_error(pome("run", "--resume", str(tmp_path)), "not a run directory")
    assert_clean_error(pome("run", "--resume", str(tmp_path / "missing")), "does not exist")


def test_resume_refuses_other_options(pome, cartpole_run: Path):
    proc = pome("run", "--resume", str(cartpole_run), "--seed", "3")
    assert_clean_error(proc, "--resume takes its config from the run directory", "--seed")


def test_existing_run_dir_is_not_overwritten(pome, cartpole_run: Path):
    before = (cartpole_run / "metrics.csv").read_text()
    proc = pome("run", "--preset", "cartpole-ppo", "--run-dir", str(cartpole_run))
    assert_clean_error(proc, "already exists", "--resume")
    assert (cartpole_run / "metrics.csv").read_text() == before


@pytest.mark.parametrize("video", ["out.avi"])
def test_bad_video_suffix(pome, cartpole_run: Path, tmp_path: Path, video: str):
    proc = pome(
        "eval", str(cartpole_run / "checkpoints" / "final.pt"), "--video", str(tmp_path / video)
    )
    assert_clean_error(proc, ".mp4 or .gif")


@pytest.mark.parametrize("args, fragment", [
    (["run", "--preset", "nope", "--dry-run"], "unknown preset 'nope'"),
    (["run", "--preset", "cartpole-ppo", "--dry-run", "ppo.num_step=64"], "did you mean"),
    (["eval", "missing.pt"], "checkpoint not found"),
])
def test_errors_from_the_console_script(args: list[str], fragment: str, tmp_path: Path):
    """The same errors through a real interpreter: one line, exit 2, no traceback."""
    assert_clean_error(run_pome(*args, cwd=tmp_path), fragment)
