"""Shared fixtures for the tests (the helpers themselves live in ``tests.helpers``)."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from tests.helpers import run_pome


@pytest.fixture
def pome():
    """The ``run_pome`` helper as a fixture."""
    return run_pome


@pytest.fixture(scope="session")
def cartpole_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-iteration CartPole run directory, shared by the tests that read one."""
    run_dir = tmp_path_factory.mktemp("runs") / "cartpole"
    proc = run_pome(
        "run",
        "--preset",
        "cartpole-pome",
        "--run-dir",
        str(run_dir),
        "--total-timesteps",
        "1024",
        "env.num_envs=4",
        "ppo.num_steps=128",
    )
    assert proc.returncode == 0, proc.stderr
    return run_dir


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch intra-op thread, restored after the test: tiny networks (SB3's, the toy
    models) train several times faster on one thread than on several that contend."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture
def sb3_logs_in_tmp_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SB3's default logger makes a folder under the system's temporary directory at every
    ``learn``; during the test, the temporary directory is the test's own ``tmp_path``."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
