"""What each run of a sweep is given to do: its directory, its log, its stop-request file and
the two ``pome run`` command lines (to start it, and to resume it), built once by the driver.

Resources become config: a run's ``torch_threads`` and ``env.num_threads`` are its CPUs
(unless overridden), and ``--device`` follows ``--gpus-per-run``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from pome_cli.experiments.sweep.plan import RunSpec
from pome_cli.experiments.sweep.state import log_path, stop_request_path


def run_commands(spec: RunSpec, run_dir: Path, extra: list[str], overrides: list[str],
                 total_timesteps: int | None, device: str) -> dict[str, list[str]]:
    """The ``pome run`` command lines of a run: to start it, and to resume it."""
    base = [sys.executable, "-m", "pome_cli", "run"]
    new = [*base, "--preset", spec.source, "--env", spec.env_id, "--seed", str(spec.seed),
           "--run-dir", str(run_dir), "--device", device]
    if total_timesteps is not None:
        new += ["--total-timesteps", str(total_timesteps)]
    return {"new": [*new, *extra, *overrides],
            "resume": [*base, "--resume", str(run_dir), "--device", device]}


def thread_overrides(cpus_per_run: float, overrides: list[str]) -> list[str]:
    """``torch_threads`` and ``env.num_threads`` = the run's CPUs, and ``model_fit=inline``
    (its torch threads take all of its CPUs, so a fit beside them would take theirs), unless
    overridden."""
    threads = max(1, int(cpus_per_run))
    given = {item.split("=", 1)[0].strip() for item in overrides}
    settings = {"torch_threads": str(threads), "env.num_threads": str(threads),
                "model_fit": "inline"}
    return [f"{key}={value}" for key, value in settings.items() if key not in given]


def build_jobs(out: Path, specs: list[RunSpec], overrides: list[str],
               total_timesteps: int | None, cpus_per_run: float,
               gpus_per_run: float) -> dict[str, dict[str, Any]]:
    """``{run key: job}`` of :func:`~pome_cli.experiments.sweep.worker.execute_run`."""
    device = "cuda" if gpus_per_run > 0 else "cpu"
    extra = thread_overrides(cpus_per_run, overrides)
    return {
        spec.key: {
            "run_dir": str(out / spec.key),
            "log": str(log_path(out, spec.key)),
            "stop_file": str(stop_request_path(out, spec.key)),
            **run_commands(spec, out / spec.key, extra, overrides, total_timesteps, device),
        }
        for spec in specs
    }
