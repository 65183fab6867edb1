"""Stopping a sweep's run through its stop file, without Ray: the attempt's task sees the file,
sends the run SIGINT and waits for it to write its checkpoint and exit; a stale file from an
earlier, stopped sweep does not stop the next attempt.

Each run is a small script standing in for ``pome run``: it writes a config, then trains
(sleeps) until SIGINT, on which it writes ``latest.pt`` and exits 130, as ``pome run`` does.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from pome_cli.experiments.sweep.jobs import build_jobs
from pome_cli.experiments.sweep.plan import RunSpec
from pome_cli.experiments.sweep.state import stop_request_path
from pome_cli.experiments.sweep.worker import execute_run

pytestmark = pytest.mark.timeout(120)

RUN_SCRIPT = """
import signal, sys, time
from pathlib import Path

run, steps = Path(sys.argv[1]), int(sys.argv[2])
(run / "checkpoints").mkdir(parents=True, exist_ok=True)
(run / "config.yaml").write_text("seed: 1\\n")
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
print("training", flush=True)
for _ in range(steps):
    if stop:
        time.sleep(0.5)  # a checkpoint takes a moment
        (run / "checkpoints" / "latest.pt").write_bytes(b"latest")
        print("interrupted by SIGINT", flush=True)
        sys.exit(130)
    time.sleep(0.05)
(run / "checkpoints" / "final.pt").write_bytes(b"final")
"""


def job(tmp_path: Path, steps: int) -> dict[str, Any]:
    script = tmp_path / "fake_run.py"
    script.write_text(RUN_SCRIPT)
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(script), str(run_dir), str(steps)]
    return {"run_dir": str(run_dir), "log": str(tmp_path / "logs" / "run.log"),
            "stop_file": str(tmp_path / "logs" / "run.stop"), "new": cmd, "resume": cmd,
            "attempt": 1, "attempts": 1, "previous": None}


def test_a_stop_file_stops_the_run_after_it_writes_latest_pt(tmp_path: Path) -> None:
    the_job = job(tmp_path, steps=100_000)
    result: dict[str, Any] = {}
    task = threading.Thread(target=lambda: result.update(execute_run(the_job)))
    task.start()
    log = Path(the_job["log"])
    deadline = time.monotonic() + 60
    while "training" not in (log.read_text() if log.exists() else ""):
        assert time.monotonic() < deadline, "the run never started"
        time.sleep(0.1)
    Path(the_job["stop_file"]).touch()
    task.join(timeout=60)
    assert not task.is_alive()
    assert result["returncode"] == 130 and result["state"] == "interrupted"
    assert (tmp_path / "run" / "checkpoints" / "latest.pt").read_bytes() == b"latest"
    assert "interrupted by SIGINT" in log.read_text()


def test_a_stale_stop_file_does_not_stop_the_next_attempt(tmp_path: Path) -> None:
    the_job = job(tmp_path, steps=20)
    stop_file = Path(the_job["stop_file"])
    stop_file.parent.mkdir(parents=True)
    stop_file.touch()  # left by a sweep stopped before
    result = execute_run(the_job)
    assert result["state"] == "finished" and result["returncode"] == 0
    assert not stop_file.exists()


def test_every_job_names_its_stop_file_beside_its_log(tmp_path: Path) -> None:
    spec = RunSpec(preset="cartpole-ppo", env="CartPole-v1", env_id="CartPole-v1", seed=3,
                   total_steps=1024, source="cartpole-ppo")
    jobs = build_jobs(tmp_path, [spec], [], None, 1.0, 0.0)
    assert jobs[spec.key]["stop_file"] == str(stop_request_path(tmp_path, spec.key))
    assert Path(jobs[spec.key]["stop_file"]).with_suffix(".log") == Path(jobs[spec.key]["log"])

