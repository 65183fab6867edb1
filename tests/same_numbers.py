"""Eight iterations of one POME preset per env family, reduced in size, whose metrics.csv is
frozen in ``tests/data/same_numbers/``: a change that claims to keep the algorithm's numbers
(a speed-up, a refactor) must reproduce every non-timing column exactly.

    python -m tests.same_numbers          # from the repository root: rewrites the frozen files

Regenerate only for a change that is meant to move the numbers, and say so in its commit.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.metadata
import json
import sys
import tempfile
from pathlib import Path

import torch

from tests.helpers import ROOT, run_pome

DATA = ROOT / "tests" / "data" / "same_numbers"

ITERATIONS = 8

RUNS: dict[str, tuple[str, ...]] = {
    "atari": ("--preset", "atari-nondecay", "--env", "Breakout",
              "env.num_envs=2", "ppo.num_steps=32"),
    "minatar": ("--preset", "minatar-pome", "--env", "MinAtar/Breakout-v1",
                "env.num_envs=4", "ppo.num_steps=64"),
    "mujoco": ("--preset", "mujoco-pome", "--env", "Hopper-v4",
               "env.num_envs=1", "ppo.num_steps=256"),
    "cartpole": ("--preset", "cartpole-pome", "--env", "CartPole-v1",
                 "env.num_envs=4", "ppo.num_steps=64"),
}
"""Per family: the ``pome run`` arguments; the batch is ``num_envs * num_steps``."""

VOLATILE = ("charts/SPS",)
"""Columns that measure time, left out of the comparison (with every ``time/*`` column)."""


def environment() -> dict[str, str]:
    """What the frozen numbers depend on besides the code: the versions of the packages whose
    kernels compute them and the CPU's instruction sets (compiled and NumPy kernels pick their
    code by them; the MuJoCo run's numbers differ between two AVX-512 CPUs)."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("flags"))
    except (OSError, StopIteration):
        flags = ""
    versions = {}
    for package in ("torch", "numpy", "mujoco", "gymnasium", "ale-py", "MinAtar"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = "absent"
    return {
        **versions,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_flags_sha1": hashlib.sha1(" ".join(sorted(flags.split())).encode()).hexdigest(),
    }


def batch_size(args: tuple[str, ...]) -> int:
    values = dict(a.split("=", 1) for a in args if "=" in a)
    return int(values["env.num_envs"]) * int(values["ppo.num_steps"])


def stable_rows(metrics_csv: Path) -> list[dict[str, str]]:
    """The rows of ``metrics_csv`` without the timing columns."""
    with metrics_csv.open(newline="") as f:
        return [
            {k: v for k, v in row.items() if k not in VOLATILE and not k.startswith("time/")}
            for row in csv.DictReader(f)
        ]


def run(family: str, run_dir: Path, *overrides: str) -> tuple[list[dict[str, str]], str]:
    """Runs ``family``'s eight iterations into ``run_dir`` (with ``overrides``, e.g.
    ``model_fit=inline``); its stable metrics rows and what it printed."""
    args = RUNS[family]
    proc = run_pome(
        "run", *args, "--seed", "1", "--total-timesteps", str(ITERATIONS * batch_size(args)),
        "--run-dir", str(run_dir), "torch_threads=1", *overrides, timeout=300,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{family}: pome run failed:\n{proc.stderr[-2000:]}")
    return stable_rows(run_dir / "metrics.csv"), proc.stdout + proc.stderr


def frozen(family: str) -> dict:
    return json.loads((DATA / f"{family}.json").read_text())


def main() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    for family in sys.argv[1:] or RUNS:
        with tempfile.TemporaryDirectory() as tmp:
            rows, _ = run(family, Path(tmp) / "run")
        record = {"environment": environment(), "args": list(RUNS[family]), "rows": rows}
        (DATA / f"{family}.json").write_text(json.dumps(record, indent=1) + "\n")
        print(f"{family}: {len(rows)} rows")


if __name__ == "__main__":
    main()
