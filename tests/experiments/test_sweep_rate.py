"""The sweep's ``[sweep]`` line: the aggregate SPS and the ETA measured by the driver from the
runs' ``metrics.csv`` rows (a fake Ray and a fake clock), not 0 while a run starts up, between
two rows, or after the last run ended."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from pome_cli.experiments.sweep.driver import SweepDriver
from pome_cli.experiments.sweep.plan import Plan, RunSpec
from pome_cli.experiments.sweep.progress import SweepProgress, SweepRate
from pome_cli.experiments.sweep.state import SweepRecord
from pome_cli.runs.layout import RunLayout
from pome_cli.runs.metrics import METRIC_COLUMNS


class FakeClock:
    def __init__(self) -> None:
        self.now = 500.0

    def __call__(self) -> float:
        return self.now


def test_the_rate_is_measured_from_the_first_poll_with_progress() -> None:
    clock = FakeClock()
    rate = SweepRate(clock)
    assert rate.update(4_096) is None  # what the invocation starts from (earlier runs)
    clock.now += 20.0
    assert rate.update(4_096) is None  # start-up: no run has logged an iteration
    clock.now += 1.0
    assert rate.update(6_144) is None  # the first row: where the rate starts
    clock.now += 2.0
    assert rate.update(10_240) == 2_048.0  # 4,096 steps in 2 s
    clock.now += 2.0
    assert rate.update(10_240) == 1_024.0  # between two rows: still measured, not 0


class ScriptedRay:
    """One run, no task: each ``wait`` is a second on ``clock`` in which the run logs the
    step of ``script`` (``None``: no row that second); after the script the run has its
    ``final.pt`` and its task returns."""

    def __init__(self, run_dir: Path, script: list[int | None], clock: FakeClock) -> None:
        self.run_dir, self.script, self.clock = run_dir, list(script), clock

    def submit(self, job: dict[str, Any]) -> int:
        self.run_dir.mkdir(parents=True)
        (self.run_dir / "metrics.csv").write_text(",".join(METRIC_COLUMNS) + "\n")
        return 0

    def wait(self, refs: list[int], num_returns: int, timeout: float) -> tuple[list, list]:
        self.clock.now += 1.0
        step = self.script.pop(0)
        if step is not None:
            # charts/SPS as pome run logs it: since its start, start-up included (low)
            row = [str(step), "1", "1.0"] + ["nan"] * (len(METRIC_COLUMNS) - 3)
            with (self.run_dir / "metrics.csv").open("a") as f:
                f.write(",".join(row) + "\n")
        if self.script:
            return [], refs
        layout = RunLayout(self.run_dir)
        layout.final.parent.mkdir(parents=True, exist_ok=True)
        layout.final.write_bytes(b"")
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref: int) -> dict[str, Any]:
        return {"state": "finished", "returncode": 0, "error": None, "action": "new",
                "steps": 8_192, "sps": 1.0, "host": "here", "wall_s": 9.0}


def test_the_sweep_line_shows_the_measured_rate_and_eta(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert METRIC_COLUMNS[:3] == ("global_step", "iteration", "charts/SPS")
    spec = RunSpec("p", "E", "E-v0", 1, 8_192, "p")
    record = SweepRecord.open(tmp_path, Plan(("p",), ("E",), (1,), None, ()), [spec])
    clock = FakeClock()
    # Start-up for 2 s, then a row of 2,048 steps a second with a second's gap.
    ray = ScriptedRay(tmp_path / spec.key, [None, None, 2_048, 4_096, None, 6_144, 8_192],
                      clock)
    jobs = {spec.key: {"run_dir": str(tmp_path / spec.key), "log": "unused", "new": ["n"],
                       "resume": ["r"]}}
    with SweepProgress(1, interval=0.0) as progress:
        driver = SweepDriver(record, [spec], jobs, ray.submit, ray, 1, progress,
                             rate=SweepRate(clock))
        driver.run()
        driver.poll(force=True)
    lines = [line for line in capsys.readouterr().err.splitlines()
             if line.startswith("[sweep]")]
    shown = [tuple(re.findall(r"\| ([^|]+) SPS \| ETA ([^|]+)$", line)[0]) for line in lines]
    assert shown == [
        ("—", "—"),  # start-up: nothing logged
        ("—", "—"),
        ("—", "—"),  # the first row: the rate starts here
        ("2,048", "2s"),  # 2,048 steps in 1 s; 4,096 left
        ("1,024", "4s"),  # no row this second: 2,048 steps in 2 s
        ("1,365", "2s"),  # 4,096 in 3 s; 2,048 left: 1.5 s
        ("1,536", "0s"),  # finished: 6,144 in 4 s
        ("1,536", "0s"),  # the last line, nothing in flight: still the sweep's rate
    ]
    assert lines[-1].startswith("[sweep] done 1 | running 0 | failed 0 | left 0 |")
    assert json.loads(record.path.read_text())["runs"][spec.key]["state"] == "finished"
