"""A run directory's ``provenance.json``: the commit (and dirty flag) of the checkout the code
ran from, or the installed version without one; the versions of the imported packages, the
CPU and the device; one segment per start of the run."""

from __future__ import annotations

import json
import platform
import subprocess
import types
from pathlib import Path

import pytest

from pome_cli.runs import provenance
from pome_cli.runs.errors import UserError
from tests.helpers import ROOT, run_pome

TINY = ["--preset", "cartpole-pome", "--total-timesteps", "64", "env.num_envs=2",
        "ppo.num_steps=32"]  # one iteration


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t",
                           *args], capture_output=True, text=True, check=True).stdout.strip()


def _head(repo: Path) -> str | None:
    proc = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    return proc.stdout.strip() if proc.returncode == 0 else None


def test_a_run_records_its_code_and_machine_and_each_resume(tmp_path: Path) -> None:
    import gymnasium
    import torch

    run_dir = tmp_path / "run"
    before = _head(ROOT)
    proc = run_pome("run", *TINY, "--run-dir", str(run_dir), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    after = _head(ROOT)
    data = json.loads((run_dir / "provenance.json").read_text())
    assert data["format"] == 1 and len(data["segments"]) == 1
    first = data["segments"][0]
    assert first["start_step"] == 0
    if before is None:  # the tests run outside a checkout
        assert first["commit"] is None and first["dirty"] is None
    else:  # this repository's HEAD (another commit may land while the run runs)
        assert first["commit"] in {before, after}
        assert isinstance(first["dirty"], bool)
    assert first["pome_rl"] == provenance.installed_version()
    assert first["python"] == platform.python_version()
    assert first["packages"]["torch"] == torch.__version__
    assert first["packages"]["gymnasium"] == gymnasium.__version__
    assert set(first["packages"]) == {"torch", "gymnasium", "ale-py", "mujoco", "minatar"}
    for name in ("ale-py", "mujoco", "minatar"):
        value = first["packages"][name]
        assert value in {provenance.NOT_IMPORTED, provenance.installed_version(name)}, name
    assert first["cpu"] == provenance.cpu_model()
    assert first["device"] == "cpu"
    assert first["started_at"].endswith("Z")

    # A resume adds a segment from the step it resumes at.
    (run_dir / "checkpoints" / "final.pt").unlink()
    proc = run_pome("run", "--resume", str(run_dir), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    segments = json.loads((run_dir / "provenance.json").read_text())["segments"]
    assert [s["start_step"] for s in segments] == [0, 64]
    assert segments[0] == first
    assert not list(run_dir.glob(".provenance.json.*"))  # no temporary file left


@pytest.fixture
def checkout(tmp_path: Path) -> Path:
    """A git checkout whose ``pkg/__init__.py`` is committed; returns ``pkg``."""
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    (repo / "pkg" / "__init__.py").write_text("x = 1\n")
    _git(repo, "init", "-q")
    _git(repo, "add", "pkg/__init__.py")
    _git(repo, "commit", "-q", "-m", "one")
    return repo / "pkg"


def test_the_commit_and_dirty_flag_of_the_checkout(checkout: Path) -> None:
    repo = checkout.parent
    code = provenance.code_version(checkout)
    assert code == {"commit": _git(repo, "rev-parse", "HEAD"), "dirty": False,
                    "pome_rl": provenance.installed_version()}
    (repo / "notes.txt").write_text("untracked\n")  # an untracked file: still clean
    assert provenance.code_version(checkout)["dirty"] is False
    (checkout / "__init__.py").write_text("x = 2\n")  # a tracked file modified
    assert provenance.code_version(checkout)["dirty"] is True
    _git(repo, "commit", "-q", "-am", "two")
    code = provenance.code_version(checkout)
    assert code["commit"] == _git(repo, "rev-parse", "HEAD") and code["dirty"] is False


def test_without_a_checkout_or_git_the_installed_version_only(tmp_path: Path,
                                                              checkout: Path) -> None:
    none = {"commit": None, "dirty": None, "pome_rl": provenance.installed_version()}
    plain = tmp_path / "site-packages" / "pkg"
    plain.mkdir(parents=True)
    (plain / "__init__.py").write_text("")
    assert provenance.code_version(plain) == none  # not in a git checkout
    (checkout / "vendored").mkdir()
    (checkout / "vendored" / "__init__.py").write_text("")
    assert provenance.code_version(checkout / "vendored") == none  # in one, but not tracked
    assert provenance.code_version(checkout, git=str(tmp_path / "no-git")) == none
    assert provenance.installed_version("no-such-distribution-here") == "not installed"


def test_versions_of_the_imported_packages_only() -> None:
    torch_like = types.ModuleType("torch")
    torch_like.__version__ = "9.9.9"  # type: ignore[attr-defined]
    gymnasium = pytest.importorskip("gymnasium")
    without_version = types.ModuleType("gymnasium")  # read from its distribution instead
    versions = provenance.package_versions({"torch": torch_like, "gymnasium": without_version})
    assert versions == {"torch": "9.9.9", "gymnasium": gymnasium.__version__,
                        "ale-py": "not imported", "mujoco": "not imported",
                        "minatar": "not imported"}


def test_the_cpu_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Some  CPU @ 2.0GHz\n"
                       "processor\t: 1\nmodel name\t: Some  CPU @ 2.0GHz\n")
    assert provenance.cpu_model(cpuinfo) == "Some CPU @ 2.0GHz"
    monkeypatch.setattr(platform, "processor", lambda: "arm")
    assert provenance.cpu_model(tmp_path / "absent") == "arm"
    cpuinfo.write_text("processor\t: 0\nBogoMIPS\t: 50.00\n")  # no model name (some ARM)
    assert provenance.cpu_model(cpuinfo) == "arm"


def test_a_segment_is_added_and_an_unreadable_file_replaced(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    assert provenance.read_segments(run_dir) is None
    first = provenance.record_segment(run_dir, 0, "cpu")
    second = provenance.record_segment(run_dir, 128, "cpu")
    assert provenance.read_segments(run_dir) == [first, second]
    (run_dir / "provenance.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        provenance.read_segments(run_dir)
    third = provenance.record_segment(run_dir, 256, "cpu")
    assert provenance.read_segments(run_dir) == [third]  # the steps before: not recorded
    (run_dir / "provenance.json").write_text('{"format": 2, "segments": []}')
    with pytest.raises(ValueError, match="format 1"):
        provenance.read_segments(run_dir)


def test_a_file_that_cannot_be_written_is_one_line(tmp_path: Path) -> None:
    in_the_way = tmp_path / "file"
    in_the_way.write_text("")
    with pytest.raises(UserError, match=r"cannot write .*provenance\.json: ") as caught:
        provenance.record_segment(in_the_way, 0, "cpu")
    assert "\n" not in str(caught.value)
