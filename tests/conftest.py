"""Shared helpers for the tests."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_pome(
    *args: str,
    timeout: float = 240,
    env: dict[str, str] | None = None,
    unset: tuple[str, ...] = (),
    cwd: Path | None = None,
) -> subprocess.CompletedProcess[str]:
    """Runs ``python -m pome_cli ARGS`` and returns the finished process (text output)."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    for name in unset:
        full_env.pop(name, None)
    return subprocess.run(
        [sys.executable, "-m", "pome_cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=cwd,
    )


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


def pome_in_process(*args: str) -> tuple[int, str, str]:
    """Runs ``pome ARGS`` in this process (sharing its Ray, if any): (code, stdout, stderr)."""
    from pome_cli.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main(list(args))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        else:
            code = 0
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(autouse=True)
def _restore_torch_threads():
    """A Trainer built in-process may set torch's thread count: give each test the default."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
