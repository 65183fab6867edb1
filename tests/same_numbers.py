"""Eight iterations of one POME preset per env family, reduced in size, run twice on this machine:
with this checkout's code and with the code of the commit that ``tests/data/same_numbers/
reference.json`` names for the family. A change that claims to keep the algorithm's numbers (a
speed-up, a refactor) must reproduce every non-timing column of ``metrics.csv`` exactly.

The reference is the named commit's ``pome_cli``, ``wrappers`` and ``presets`` (``git archive``
into a temporary folder), run with ``python -P`` (from Python 3.11) in a temporary folder and
that folder first on ``PYTHONPATH``, so that nothing of the checkout is imported; the checkout's
run is the same command with the checkout's root instead. Both runs share the machine, the
installed packages and one torch thread, so on any machine the same code gives the same bits in
both, and the comparison is exact. A tolerance cannot stand in for it: the learner computes in
float32 and has no float64 mode (nor has its NumPy rollout policy), and a reordering of its sums
(``torch_threads=2`` against 1) moves the eight iterations' metrics far beyond float32's rounding
and as far as small real changes do (docs/tests.md gives the measured differences).

    python -m tests.same_numbers [FAMILY ...]                  # both runs; what differs
    python -m tests.same_numbers --regen "REASON" FAMILY ...   # HEAD becomes their reference

Name a new reference only for a change that is meant to move a family's numbers, once it is
committed (``--regen`` refuses uncommitted code), and say so in the commit.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from tests.helpers import ROOT, generous

DATA = ROOT / "tests" / "data" / "same_numbers"
REFERENCE = DATA / "reference.json"
"""Per family: ``{"commit": SHA, "reason": ...}``, the commit whose code gives the numbers."""

CODE = ("pome_cli", "wrappers", "presets")
"""The packages whose code computes the numbers (the rest comes from the installed packages)."""

ITERATIONS = 8

RUNS: dict[str, tuple[str, ...]] = {
    "atari": ("--preset", "atari-nondecay", "--env", "Breakout",
              "env.num_envs=2", "ppo.num_steps=32"),
    "minatar": ("--preset", "minatar-pome", "--env", "MinAtar/Breakout-v1",
                "env.num_envs=4", "ppo.num_steps=64"),
    "mujoco": ("--preset", "mujoco-pome", "--env", "Hopper-v4",
               "env.num_envs=1", "ppo.num_steps=256",
               "ppo.num_minibatches=4", "pome.model_minibatches=4"),
    "cartpole": ("--preset", "cartpole-pome", "--env", "CartPole-v1",
                 "env.num_envs=4", "ppo.num_steps=64", "pome.alpha_schedule=linear"),
}
"""Per family: the ``pome run`` arguments; the batch is ``num_envs * num_steps`` (MuJoCo's in 4
minibatches instead of 32, for the PPO update and the model's fit, so that its eight iterations
take seconds). CartPole's α is annealed (``alpha_schedule: linear``, as in the ``*-decay``
presets), the other families' held constant."""

VOLATILE = ("charts/SPS",)
"""Columns that measure time, left out of the comparison (with every ``time/*`` column)."""

Rows = list[dict[str, str]]

SAFE_PATH = ["-P"] if sys.version_info >= (3, 11) else []
"""Python's option that keeps the working folder off ``sys.path`` (the runs' working folder is a
temporary one either way)."""


class Unavailable(Exception):
    """The checkout cannot give the reference's code: no git, no repository, or a shallow
    clone without the named commit."""


def batch_size(args: tuple[str, ...]) -> int:
    values = dict(a.split("=", 1) for a in args if "=" in a)
    return int(values["env.num_envs"]) * int(values["ppo.num_steps"])


def stable_rows(metrics_csv: Path) -> Rows:
    """The rows of ``metrics_csv`` without the timing columns."""
    with metrics_csv.open(newline="") as f:
        return [
            {k: v for k, v in row.items() if k not in VOLATILE and not k.startswith("time/")}
            for row in csv.DictReader(f)
        ]


def differences(got: Rows, want: Rows) -> list[str]:
    """Where ``got`` differs from the reference ``want``: one line per differing value, over the
    reference's columns (a column only ``got`` has is new, not a change of the numbers)."""
    out = [f"{len(got)} rows, the reference has {len(want)}"] if len(got) != len(want) else []
    for i, (g, w) in enumerate(zip(got, want, strict=False)):
        out += [f"row {i} {k}: {g.get(k, '(absent)')} (reference {v})"
                for k, v in w.items() if g.get(k) != v]
    return out


class Run:
    """One ``pome run`` of ``family``'s eight iterations with the code under ``code`` (a folder
    holding ``pome_cli``, ``wrappers`` and ``presets``), started in the background."""

    def __init__(self, code: Path, family: str, run_dir: Path, *overrides: str) -> None:
        args = RUNS[family]
        self.family, self.run_dir = family, run_dir
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        self.output = run_dir.parent / f"{run_dir.name}.out"  # a file: a pipe could fill up
        path = os.pathsep.join([str(code), *filter(None, [os.environ.get("PYTHONPATH")])])
        with self.output.open("w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, *SAFE_PATH, "-m", "pome_cli", "run", *args, "--seed", "1",
                 "--total-timesteps", str(ITERATIONS * batch_size(args)),
                 "--run-dir", str(run_dir), "torch_threads=1", *overrides],
                stdout=out, stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1"},
                cwd=run_dir.parent,
            )

    def result(self) -> tuple[Rows, str]:
        """Waits for the run: its stable metrics rows and what it printed."""
        try:
            self.proc.wait(timeout=generous(300))
        except subprocess.TimeoutExpired:
            self.stop()
            raise
        printed = self.output.read_text(errors="replace")
        if self.proc.returncode != 0:
            raise RuntimeError(f"{self.family}: pome run failed:\n{printed[-2000:]}")
        return stable_rows(self.run_dir / "metrics.csv"), printed

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def git(*args: str) -> subprocess.CompletedProcess[bytes]:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True,
                              timeout=generous(60))
    except FileNotFoundError as exc:
        raise Unavailable("git is not installed") from exc


def named_commit(family: str) -> str:
    """The commit ``reference.json`` names for ``family``."""
    return json.loads(REFERENCE.read_text())[family]["commit"]


def extract(commit: str, dest: Path) -> None:
    """The code of ``commit`` (:data:`CODE`) into ``dest``."""
    top = git("rev-parse", "--show-toplevel")
    if top.returncode != 0 or Path(top.stdout.decode().strip()).resolve() != ROOT.resolve():
        raise Unavailable(f"{ROOT} is not a git checkout: the reference is commit {commit}")
    archive = git("archive", "--format=tar", f"{commit}^{{commit}}", *CODE)
    if archive.returncode != 0:
        shallow = git("rev-parse", "--is-shallow-repository").stdout.strip() == b"true"
        if shallow:
            raise Unavailable(f"commit {commit} is not in this shallow clone: "
                              "git fetch --unshallow")
        raise RuntimeError(f"git archive {commit}: {archive.stderr.decode().strip()} (name a "
                           "commit of this history: python -m tests.same_numbers --regen)")
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        if hasattr(tarfile, "data_filter"):
            tar.extractall(dest, filter="data")
        else:  # Python < 3.10.12: the archive is this repository's own
            tar.extractall(dest)


class Reference:
    """The reference runs of a session under ``directory``: each named commit's code extracted
    once, each ``(family, overrides)`` run once, with the model fitted inline."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._runs: dict[tuple[str, ...], Run] = {}
        self._rows: dict[tuple[str, ...], Rows] = {}

    def code(self, family: str) -> Path:
        commit = named_commit(family)
        dest = self.directory / "code" / commit
        if not dest.exists():
            partial = dest.with_name(commit + ".partial")
            extract(commit, partial)
            partial.rename(dest)
        return dest

    def start(self, family: str, *overrides: str) -> None:
        """Starts the reference run of ``family`` (beside what the caller runs next)."""
        key = (family, *overrides)
        if key not in self._runs:
            run_dir = self.directory / "runs" / str(len(self._runs)) / "run"
            self._runs[key] = Run(self.code(family), family, run_dir, "model_fit=inline",
                                  *overrides)

    def rows(self, family: str, *overrides: str) -> Rows:
        key = (family, *overrides)
        if key not in self._rows:
            self.start(family, *overrides)
            self._rows[key] = self._runs[key].result()[0]
        return self._rows[key]

    def close(self) -> None:
        for run in self._runs.values():
            run.stop()


def regen(families: list[str], reason: str) -> None:
    """Names HEAD as the reference of ``families``, where HEAD's code is the checkout's."""
    dirty = git("status", "--porcelain", "--", *CODE).stdout.decode().strip()
    if dirty:
        sys.exit(f"uncommitted changes to the code, commit them first:\n{dirty}")
    head = git("rev-parse", "HEAD").stdout.decode().strip()
    record = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    for family in families:
        record[family] = {"commit": head, "reason": reason}
    REFERENCE.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    print(f"{', '.join(families)}: reference {head}")


def compare(families: list[str]) -> int:
    """Runs each family with the checkout's code and the reference's; prints what differs."""
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        reference = Reference(Path(tmp) / "reference")
        try:
            for family in families:
                reference.start(family)
                rows, _ = Run(ROOT, family, Path(tmp) / family / "run", "model_fit=inline"
                              ).result()
                diff = differences(rows, reference.rows(family))
                failed += bool(diff)
                print(f"{family} against {named_commit(family)}: "
                      + ("the same numbers" if not diff else "\n  " + "\n  ".join(diff[:20])))
        finally:
            reference.close()
    return 1 if failed else 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.same_numbers", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("families", nargs="*", metavar="FAMILY",
                        help=f"of {', '.join(sorted(RUNS))} (default: all)")
    parser.add_argument("--regen", metavar="REASON",
                        help="name HEAD as the families' reference, for REASON (one line)")
    args = parser.parse_args(argv)
    families = args.families or sorted(RUNS)
    if unknown := sorted(set(families) - set(RUNS)):
        parser.error(f"unknown families {unknown}: choose from {sorted(RUNS)}")
    if args.regen is not None:
        regen(families, args.regen)
        return 0
    return compare(families)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
