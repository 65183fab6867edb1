"""Runtime state is explicit: building (and training) a PPOTrainer changes no process-wide
setting; ``pome run`` sets torch's threads and the signal handlers, and restores them."""

from __future__ import annotations

import io
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from pome_cli.cli import run_command
from pome_cli.learning.learner import PPOTrainer
from pome_cli.runs import config as config_mod
from pome_cli.runs.run_logger import RunLogger
from pome_cli.runs.runtime import StopFlag, torch_threads
from tests.helpers import generous

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def other_thread_count() -> int:
    """A thread count that differs from the current one."""
    return 2 if torch.get_num_threads() == 1 else 1


def test_a_trainer_changes_no_process_wide_setting(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    handlers = {sig: signal.getsignal(sig) for sig in SIGNALS}
    rng = torch.get_rng_state()
    cfg = config_mod.resolve("cartpole-pome", ["env.num_envs=2", "ppo.num_steps=8"],
                             {"ppo.total_timesteps": 32, "torch_threads": other_thread_count()})
    trainer = PPOTrainer(cfg)
    try:
        assert torch.get_num_threads() == threads
        assert {sig: signal.getsignal(sig) for sig in SIGNALS} == handlers
        assert torch.equal(torch.get_rng_state(), rng)
        logger = RunLogger(tmp_path, config={}, run_name="t", tensorboard=False)
        trainer.train(tmp_path, logger, max_iterations=1)
        logger.close()
        assert torch.get_num_threads() == threads
        assert {sig: signal.getsignal(sig) for sig in SIGNALS} == handlers
        assert torch.equal(torch.get_rng_state(), rng)
    finally:
        trainer.close()


def test_torch_threads_sets_the_count_for_its_block_only() -> None:
    before, other = torch.get_num_threads(), other_thread_count()
    with torch_threads(other):
        assert torch.get_num_threads() == other
    assert torch.get_num_threads() == before
    with torch_threads(0):  # 0: torch's own count, untouched
        assert torch.get_num_threads() == before


def test_pome_run_builds_its_trainer_under_the_configured_threads(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen: list[int] = []

    class Recorder:
        notices: tuple[str, ...] = ()

        def __init__(self, cfg: Any, *, device: torch.device) -> None:
            seen.append(torch.get_num_threads())

        def summary(self) -> str:
            return "summary"

        def close(self) -> None:
            pass

    monkeypatch.setattr(run_command, "PPOTrainer", Recorder)
    before, other = torch.get_num_threads(), other_thread_count()
    code = run_command.start_run("cartpole-ppo", [f"torch_threads={other}"], {}, dry_run=True)
    assert code == 0 and seen == [other]
    assert torch.get_num_threads() == before
    assert capsys.readouterr().out.rstrip().endswith("summary")


def test_a_stop_flag_catches_sigterm_while_installed_only() -> None:
    before = {sig: signal.getsignal(sig) for sig in SIGNALS}
    with StopFlag() as stop:
        assert not stop and signal.getsignal(signal.SIGINT) != before[signal.SIGINT]
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + generous(5)
        while not stop and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.signum == signal.SIGTERM
    assert {sig: signal.getsignal(sig) for sig in SIGNALS} == before


def test_the_first_signal_says_at_once_what_happens_and_a_second_sigint_stops_now() -> None:
    out = io.StringIO()
    with StopFlag(notice="the run stops after this iteration", second_sigint_stops_now=True,
                  stream=out) as stop:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + generous(5)
        while not stop and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.signum == signal.SIGINT
        assert out.getvalue().strip() == "SIGINT: the run stops after this iteration"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the handler runs here, between bytecodes
    assert out.getvalue().count("SIGINT") == 1


def test_a_second_sigterm_does_not_stop_at_once() -> None:
    """Only Ctrl-C escalates: a scheduler's repeated SIGTERM keeps the graceful stop."""
    with StopFlag(second_sigint_stops_now=True, stream=io.StringIO()) as stop:
        for _ in range(2):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        assert stop.signum == signal.SIGTERM
