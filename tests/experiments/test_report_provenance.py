"""``pome report``'s provenance: per preset the commits, versions, CPUs and devices its runs
recorded, a warning (stderr and report.md) where one preset's runs mix them, and *not
recorded* for runs without the file (the committed older studies)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from pome_cli.experiments.report import intervals as report_intervals
from pome_cli.experiments.report.provenance import preset_provenance
from pome_cli.experiments.report.reading import find_runs
from tests.helpers import ROOT, pome_in_process

COMMITTED = ROOT / "docs" / "results" / "mujoco" / "runs"
SOURCE = COMMITTED / "mujoco-ppo" / "HalfCheetah-v4" / "seed1"  # no provenance.json
A, B = "a" * 40, "b" * 40


@pytest.fixture(autouse=True)
def few_bootstrap_reps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Few bootstrap replications: the intervals are not what these tests are about."""
    monkeypatch.setattr(report_intervals, "BOOTSTRAP_REPS", 100)


def segment(commit: str | None = A, *, start_step: int = 0, dirty: bool | None = False,
            torch: str = "2.4.0", cpu: str = "Some CPU") -> dict[str, Any]:
    return {"start_step": start_step, "started_at": "2026-01-01T00:00:00Z", "commit": commit,
            "dirty": dirty, "pome_rl": "0.1.0", "python": "3.11.7",
            "packages": {"torch": torch, "gymnasium": "1.0.0", "ale-py": "not imported",
                         "mujoco": "3.1.0", "minatar": "not imported"},
            "cpu": cpu, "device": "cpu"}


def run(root: Path, key: str, *segments: dict[str, Any]) -> Path:
    """A committed-style run (config.yaml and the CSVs) at ``root/key``, with a provenance
    file of ``segments`` (none without)."""
    path = root / key
    shutil.copytree(SOURCE, path)
    if segments:
        (path / "provenance.json").write_text(json.dumps({"format": 1,
                                                          "segments": list(segments)}))
    return path


def report(runs: Path, out: Path) -> tuple[str, str]:
    """``pome report RUNS --out OUT``: (report.md's provenance section, stderr)."""
    code, _, err = pome_in_process("report", str(runs), "--out", str(out), "--paper", "none")
    assert code == 0, err
    text = (out / "report.md").read_text()
    return text.split("## Provenance", 1)[1].split("\n## ", 1)[0], err


def test_two_runs_of_one_preset_at_different_commits_warn(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    run(runs, "mujoco-ppo/HalfCheetah-v4/seed1", segment(A))
    run(runs, "mujoco-ppo/HalfCheetah-v4/seed2", segment(B))
    run(runs, "mujoco-pome/HalfCheetah-v4/seed1", segment(A))
    run(runs, "mujoco-pome/HalfCheetah-v4/seed2", segment(A))
    section, err = report(runs, tmp_path / "out")
    warning = f"the runs of mujoco-ppo differ in commit ({A[:12]} in 1 run, {B[:12]} in 1 run)"
    assert f"warning: {warning}\n" in err
    assert f"- **warning**: {warning}" in section
    assert "mujoco-pome differ" not in err + section  # its runs agree
    rows = {line.split(" | ")[0].lstrip("| "): line for line in section.splitlines()
            if line.startswith("| mujoco-")}
    assert rows["mujoco-ppo"].startswith(f"| mujoco-ppo | 2 of 2 | {A[:12]}, {B[:12]} | no |")
    assert rows["mujoco-pome"] == (f"| mujoco-pome | 2 of 2 | {A[:12]} | no | 0.1.0 | 3.11.7 "
                                   "| 2.4.0 | 1.0.0 | not imported | 3.1.0 | not imported | "
                                   "Some CPU | cpu |")


def test_a_resume_on_another_machine_or_versions_warns(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    run(runs, "mujoco-ppo/HalfCheetah-v4/seed1", segment(),
        segment(start_step=4096, torch="2.5.0", cpu="Other CPU"))
    run(runs, "mujoco-ppo/HalfCheetah-v4/seed2", segment(dirty=True))
    found, order = find_runs(runs)
    (summary,) = preset_provenance(found, order)
    assert summary.mixed == {"dirty": ["no", "yes"], "torch": ["2.4.0", "2.5.0"],
                             "CPU": ["Some CPU", "Other CPU"]}
    _, err = report(runs, tmp_path / "out")
    assert ("warning: the runs of mujoco-ppo differ in dirty (no in 1 run, yes in 1 run), "
            "torch (2.4.0 in 2 runs, 2.5.0 in 1 run), CPU (Some CPU in 2 runs, Other CPU in 1 "
            "run)\n") in err


def test_runs_without_provenance_are_not_recorded(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for seed in (1, 2):  # the committed study's files as they are
        run(runs, f"mujoco-ppo/HalfCheetah-v4/seed{seed}")
    run(runs, "mujoco-pome/HalfCheetah-v4/seed1", segment(A))
    run(runs, "mujoco-pome/HalfCheetah-v4/seed2")  # one of two recorded: no mix
    damaged = run(runs, "mujoco-pome/HalfCheetah-v4/seed3")
    (damaged / "provenance.json").write_text("{damaged")
    section, err = report(runs, tmp_path / "out")
    assert "differ in" not in err
    warnings = [line for line in err.splitlines() if "provenance" in line]
    assert len(warnings) == 1 and warnings[0].startswith(
        "warning: mujoco-pome/HalfCheetah-v4/seed3: provenance.json cannot be read (not JSON")
    assert warnings[0].endswith("; counted as not recorded")
    cells = "not recorded | " * 11
    assert f"| mujoco-ppo | 0 of 2 | {cells.removesuffix(' | ')} |" in section
    assert f"| mujoco-pome | 1 of 3 | {A[:12]} | no |" in section
    assert "No preset's recorded runs mix" not in section  # the damaged file's warning


def test_the_committed_older_study_reports_not_recorded() -> None:
    found, order = find_runs(COMMITTED)
    assert not list(COMMITTED.rglob("provenance.json"))
    summaries = preset_provenance(found, order)
    assert [(s.preset, s.recorded, s.mixed) for s in summaries] == [
        (p, 0, {}) for p in order]
    assert all(s.runs == sum(r.preset == s.preset for r in found) for s in summaries)
